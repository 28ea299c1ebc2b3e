"""Photometric matching cost of the training-free method: plane-sweep warping and windowed ZNCC.

Shapes: S source views, D hypotheses, h x w the stage resolution. Everything is plain tensor code
(no learned parameters). Pixel convention: integer pixel (x, y) back-projects through K^-1 [x,y,1]
and grid_sample uses align_corners=True with x / ((W-1)/2) - 1, so no half-pixel shift anywhere.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from . import native

# Luma weights: ZNCC runs on one channel; colour adds little once the cost is mean/scale invariant.
_LUMA = (0.299, 0.587, 0.114)


def to_gray(imgs: torch.Tensor) -> torch.Tensor:
    """[V,3,H,W] RGB in [0,1] -> [V,1,H,W] luma."""
    w = imgs.new_tensor(_LUMA).view(1, 3, 1, 1)
    return (imgs * w).sum(1, keepdim=True)


def downsample(img: torch.Tensor, factor: int) -> torch.Tensor:
    """[N,C,H,W] -> [N,C,(H-1)//f+1,(W-1)//f+1], low-res pixel i sampling full-res pixel f*i.

    Matches the plain K scaling of the workspace (x_low = x_full / f, no half-pixel shift): a
    [1,2,1]/4 blur centred on the kept even pixels, then stride 2, repeated log2(f) times.
    """
    while factor > 1:
        x = F.pad(img, (1, 1, 1, 1), mode="replicate")
        x = 0.25 * (x[..., 0:-2:2] + x[..., 2::2]) + 0.5 * x[..., 1:-1:2]  # columns 0, 2, 4, ...
        img = 0.25 * (x[..., 0:-2:2, :] + x[..., 2::2, :]) + 0.5 * x[..., 1:-1:2, :]
        factor //= 2
    return img


def box(x: torch.Tensor, k: int) -> torch.Tensor:
    """Separable k x k mean over [N,C,h,w] (border windows average only their in-image pixels)."""
    p = k // 2
    x = F.avg_pool2d(x, (1, k), stride=1, padding=(0, p), count_include_pad=False)
    return F.avg_pool2d(x, (k, 1), stride=1, padding=(p, 0), count_include_pad=False)


def pixel_rays(K: torch.Tensor, h: int, w: int) -> torch.Tensor:
    """K^-1 [x, y, 1] for integer pixels: [3, h, w]."""
    y, x = torch.meshgrid(torch.arange(h, dtype=K.dtype, device=K.device),
                          torch.arange(w, dtype=K.dtype, device=K.device), indexing="ij")
    pix = torch.stack([x, y, torch.ones_like(x)], 0).reshape(3, -1)
    return (torch.linalg.inv(K) @ pix).reshape(3, h, w)


def warp_sources(src: torch.Tensor, K_ref: torch.Tensor, E_ref: torch.Tensor, K_src: torch.Tensor,
                 E_src: torch.Tensor, hyp: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Sample every source image at every reference pixel and depth hypothesis.

    src [S,C,hs,ws] (source images at the stage resolution), K_ref [3,3], E_ref [4,4],
    K_src [S,3,3], E_src [S,4,4], hyp [D,h,w] per-pixel depths of the reference view.
    Returns warped [S,C,D,h,w] and valid [S,D,h,w] (bool: in front of the camera and inside the
    source image, judged by warping a ones channel along).
    """
    S, C, hs, ws = src.shape
    D, h, w = hyp.shape
    ray = pixel_rays(K_ref, h, w).reshape(3, -1)  # [3,hw]
    rel = E_src @ torch.linalg.inv(E_ref)  # [S,4,4] ref cam -> src cam
    # grid_sample's normalisation x / ((W-1)/2) - 1 folded into the projection: rows
    # (2/(W-1)) * row0 - row2 and (2/(H-1)) * row1 - row2 give normalised coordinates after / z.
    N = torch.tensor([[2.0 / max(ws - 1, 1), 0, -1], [0, 2.0 / max(hs - 1, 1), -1], [0, 0, 1]],
                     dtype=K_src.dtype, device=K_src.device)
    P = N @ K_src
    A = (P @ rel[:, :3, :3] @ ray).unsqueeze(2)  # [S,3,1,hw]
    b = (P @ rel[:, :3, 3:]).view(S, 3, 1, 1)
    d = hyp.reshape(1, D, h * w)
    z = torch.addcmul(b[:, 2], d, A[:, 2]).clamp_(min=1e-6)  # behind the camera -> far outside
    # written in place into the interleaved grid (a stack of the two planes was a tenth of the warp)
    grid = torch.empty(S, D, h * w, 2, dtype=z.dtype, device=z.device)
    for i in (0, 1):
        torch.addcmul(b[:, i], d, A[:, i], out=grid[..., i]).div_(z)
    grid = grid.view(S, D * h, w, 2)
    src1 = torch.cat([src, torch.ones_like(src[:, :1])], 1)
    warped = F.grid_sample(src1, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
    warped = warped.view(S, C + 1, D, h, w)
    return warped[:, :C], warped[:, C] > 0.999


def ref_stats(ref: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Window mean and variance of the reference luma [1,1,h,w] -> ([h,w], [h,w])."""
    m = box(torch.cat([ref, ref * ref], 1), k)[0]
    return m[0], (m[1] - m[0] ** 2).clamp(min=0)


def zncc_volume(ref: torch.Tensor, warped: torch.Tensor, valid: torch.Tensor, k: int,
                eps: float, use_native: bool = True) -> torch.Tensor:
    """Windowed zero-mean normalised cross-correlation, per source and hypothesis.

    ref [1,1,h,w], warped [S,1,D,h,w] luma, valid [S,D,h,w]. The window is fronto-parallel
    (each hypothesis warps the source as a plane at that depth); the slant-aware support comes
    later from GCP aggregation. ``eps`` is a variance floor added to both variances: patches with
    less texture than ~sqrt(eps) score near 0 instead of amplifying noise, which is what makes
    textureless regions come out with low confidence. Pixels whose centre projects outside the
    source (or behind it) score -1; windows straddling the border see zero padding and score low.
    Returns [S,D,h,w] in [-1,1]. On CPU in float32 the window sums run in C (native.py) when it
    builds, with the same floats as this torch code.
    """
    S, _, D, h, w = warped.shape
    mu_r, var_r = ref_stats(ref, k)
    lib = native.zncc_lib() if use_native and warped.device.type == "cpu" and warped.dtype == torch.float32 else None
    if lib is not None and warped.stride()[2:] == (h * w, w, 1) and k % 2 == 1:
        return _zncc_c(lib, ref, warped, valid, mu_r, var_r, k, eps)
    J = warped.reshape(S * D, 1, h, w)
    st = box(torch.cat([J, J * J, J * ref], 1), k).view(S, D, 3, h, w)
    mu_j, e_jj, e_rj = st.unbind(2)
    var_j = (e_jj - mu_j ** 2).clamp(min=0)
    cov = e_rj - mu_r * mu_j
    ncc = cov / torch.sqrt((var_r + eps) * (var_j + eps))
    return torch.where(valid, ncc.clamp(-1, 1), ncc.new_tensor(-1.0))


def _zncc_c(lib, ref, warped, valid, mu_r, var_r, k, eps) -> torch.Tensor:
    """zncc_volume with the window sums in C (zncc_kernels.c): warped [S,1,D,h,w] with contiguous
    planes (any source stride, e.g. warp_sources' slice), the rest as zncc_volume takes them. The
    last steps stay in torch (in place), so the result is the torch path's floats."""
    S, _, D, h, w = warped.shape
    ref_c, mu_c, var_c = ref.reshape(h, w).contiguous(), mu_r.contiguous(), var_r.contiguous()
    ncc, den = torch.empty(S, D, h, w, dtype=torch.float32), torch.empty(S, D, h, w, dtype=torch.float32)
    buf = torch.empty(3 * h * w + 3 * w, dtype=torch.float32)
    lib.zncc_box(warped.data_ptr(), warped.stride(0), S, D, h, w, ref_c.data_ptr(), mu_c.data_ptr(),
                 var_c.data_ptr(), k, float(eps), ncc.data_ptr(), den.data_ptr(), buf.data_ptr())
    ncc.div_(den.sqrt_()).clamp_(-1, 1)
    return ncc.masked_fill_(~valid, -1.0)


def best_k_mean(sim: torch.Tensor, k: int) -> torch.Tensor:
    """Occlusion-robust view aggregation: mean of the k best sources per pixel and hypothesis.

    sim [S,D,h,w], -1 where a source does not see the pixel -> [D,h,w]. An occluded source
    matches badly at the true depth; averaging only the best k keeps it from pulling the true
    hypothesis down (k=1 is noisy, k=S a plain mean that occlusions dominate). Where fewer than k
    sources see the pixel at that depth, the mean runs over those that do (at least one), so
    surface seen by a single source still gets a two-view cost instead of a -1 penalty.
    """
    S = sim.shape[0]
    k = max(1, min(k, S))
    if k == 1:
        return sim.max(0).values
    lib = native.zncc_lib() if sim.device.type == "cpu" and sim.dtype == torch.float32 and S <= 64 else None
    if lib is not None:  # the same floats in one pass (zncc_kernels.c); topk was ~0.1 CPU-s per pass
        sim = sim.contiguous()
        out = torch.empty(sim.shape[1:], dtype=sim.dtype)
        lib.best_k_mean(sim.data_ptr(), S, sim[0].numel(), k, out.data_ptr())
        return out
    top = sim.topk(k, dim=0).values  # [k,D,h,w], descending
    seen = (top > -1).sum(0).clamp_(min=1)  # sources that see the pixel among the best k
    cs = top.cumsum(0)
    return cs.gather(0, (seen - 1).unsqueeze(0))[0] / seen
