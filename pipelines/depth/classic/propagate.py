"""Geometrically consistent cost propagation (GCP) for the training-free method.

GoMVS carries each neighbour's matching cost along the local plane given by a normal before it is
aggregated (reference/gomvs.md 1.7). Without a learned 3D U-Net the aggregation here is a fixed,
edge-aware weighted mean of the 9 propagated costs, applied at several dilations (1, 2, 4, ...)
so that the support grows to ~15-30 px while every step still follows the plane.

The propagation is the network's GCP operator (`pipelines.depth.gomvs_net.gcp.gcp_sample`: ratio
rho_j = n_j.r_c / n_j.r_j, fractional index into the neighbour's own list, linear interpolation along
depth, zero outside), fused here with the weighted mean and extended to a dilation r: gcp_sample
materialises a [B,C*9,D,h,w] tensor at stride 1 or 2 only, which at full resolution costs seconds per
pass on a CPU; this version streams one neighbour at a time over shifted views. At r=1 it is
tested equal to gcp_sample (tests/depth/test_classic.py).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from . import native

try:
    from pipelines.normals.from_depth import normals_from_depth  # the normals helper's closed form
except Exception:  # pragma: no cover - depends on the tree
    normals_from_depth = None

_OFFSETS = [(dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1)]  # row-major, centre = 4


def _ray_uv(K: torch.Tensor, h: int, w: int) -> torch.Tensor:
    """[B,2,h,w] normalised ray coordinates ((x-cx)/fx, (y-cy)/fy)."""
    y = torch.arange(h, dtype=K.dtype, device=K.device).view(1, h, 1)
    x = torch.arange(w, dtype=K.dtype, device=K.device).view(1, 1, w)
    u = (x - K[:, 0, 2].view(-1, 1, 1)) / K[:, 0, 0].view(-1, 1, 1)
    v = (y - K[:, 1, 2].view(-1, 1, 1)) / K[:, 1, 1].view(-1, 1, 1)
    return torch.stack(torch.broadcast_tensors(u, v), 1)


# ----------------------------------------------------------------------------- dilated GCP
def gcp_neighbours(cost: torch.Tensor, hyp: torch.Tensor, normal: torch.Tensor | None, K: torch.Tensor,
                   r: int = 1, inverse: bool = False, shared: bool = False):
    """Yield (dy, dx, value [D,h,w], weight [D,h,w]) for the 9 neighbours at dilation r.

    The GCP operator of gomvs_net.gcp.gcp_sample (same ratio, fractional index into the neighbour's
    own list, linear interpolation along depth, zero outside fading over one interval, replicate
    borders), generalised to a dilation r and specialised to one channel without materialising the
    9x tensor: at r=1 the values equal gcp_sample(cost[None,None], ...)[0, j] (tested). ``weight`` is
    what gcp_sample returns for a volume of ones (1 inside the neighbour's list, fading to 0 over one
    interval outside). cost, hyp [D,h,w], hypotheses uniform per pixel in depth (or in 1/depth when
    ``inverse``); normal [3,h,w] or None (fronto-parallel: rho = 1); K [3,3]. ``shared`` =
    hypotheses identical at all pixels (stage 1): the fronto-parallel case then needs no gather.

    Uniform spacing makes the index affine in the centre's hypothesis number k:
    idx_k = A_j + k * B_j with per-pixel maps A_j, B_j [h,w] (linear: A = (rho*c0 - c0_j)/st_j,
    B = rho*st/st_j; inverse: A = (i0/rho - i0_j)/s_j, B = s/(rho*s_j), with c0/i0 the first
    hypothesis or its inverse and st/s the step), so the [D,h,w] work is one affine map and two
    gathers per neighbour.
    """
    D, h, w = cost.shape
    pad = lambda t: F.pad(t.unsqueeze(0), (r, r, r, r), mode="replicate")[0]  # noqa: E731
    win = lambda t, dy, dx: t[..., r + dy * r: r + dy * r + h, r + dx * r: r + dx * r + w]  # noqa: E731
    if normal is None and shared:
        one = torch.ones_like(cost)
        cost_p = pad(cost)
        for dy, dx in _OFFSETS:
            yield dy, dx, win(cost_p, dy, dx), one
        return
    # Zero slabs before and after the D axis realise "zero outside the list" with no masking.
    cost_z = F.pad(pad(cost), (0, 0, 0, 0, 1, 2))  # [D+3, h+2r, w+2r]
    if inverse:
        first, step = 1.0 / hyp[0], 1.0 / hyp[1] - 1.0 / hyp[0]
    else:
        first, step = hyp[0], hyp[1] - hyp[0]
    geo = [first[None], step[None]]
    ray = None
    if normal is not None:
        ray = torch.cat([_ray_uv(K.unsqueeze(0), h, w)[0], torch.ones_like(cost[:1])], 0)  # [3,h,w]
        geo += [normal, ray]
    geo_p = pad(torch.cat(geo, 0))
    k = torch.arange(D, dtype=cost.dtype, device=cost.device).view(D, 1, 1)
    c = (D - 1) / 2
    for dy, dx in _OFFSETS:
        if dy == 0 and dx == 0:
            yield dy, dx, cost, torch.ones_like(cost)
            continue
        g = win(geo_p, dy, dx)
        first_j, step_j = g[0], g[1]
        if normal is None:
            rho = torch.ones_like(first)
        else:
            num = (g[2:5] * ray).sum(0)
            den = (g[2:5] * g[5:8]).sum(0)
            den = torch.where(den.abs() < 1e-8, torch.sign(den) * 1e-8, den)
            rho = num / den
            rho = torch.where(torch.isfinite(rho), rho, torch.ones_like(rho))  # fronto-parallel fallback
        if inverse:
            A = (first / rho - first_j) / step_j
            B = step / (rho * step_j)
        else:
            A = (rho * first - first_j) / step_j
            B = rho * step / step_j
        A = torch.nan_to_num(A, nan=-2.0, posinf=-2.0, neginf=-2.0)
        B = torch.nan_to_num(B, nan=0.0, posinf=0.0, neginf=0.0)
        idx = torch.addcmul(A, k, B)  # [D,h,w]
        # Tap weight sum of grid_sample's zero padding: 1 inside, linear fade over one interval.
        wt = (idx - c).abs_().neg_().add_(c + 1).clamp_(0.0, 1.0)
        idx.clamp_(-1.0, float(D))
        fl = idx.floor()
        frac = idx - fl
        i0 = fl.add_(1).long()  # index into the zero-slabbed volume
        c_j = win(cost_z, dy, dx)
        v0 = c_j.gather(0, i0)
        val = torch.addcmul(v0, frac, c_j.gather(0, i0.add_(1)).sub_(v0))
        yield dy, dx, val, wt


def aggregate(cost: torch.Tensor, hyp: torch.Tensor, normal: torch.Tensor | None, K: torch.Tensor,
              gray: torch.Tensor, dilations: tuple[int, ...], gamma: float,
              inverse: bool = False, shared: bool = False) -> torch.Tensor:
    """Edge-aware geometrically consistent aggregation of a similarity volume.

    cost [D,h,w] similarity (higher = better), hyp [D,h,w] hypotheses, normal [3,h,w] or None
    (None = fronto-parallel planes, the GCP ablation: every neighbour is read at the same depth),
    K [3,3] at this resolution, gray [1,h,w] reference luma. One pass per dilation r: each pixel's
    new cost is the weighted mean of its 9 (dilated) neighbours' costs propagated along their planes.
    Weights exp(-|I_c - I_j| / gamma) keep support from crossing intensity edges (which are usually
    depth edges); the validity weight renormalises neighbours whose propagated depth left their
    hypothesis list. Returns [D,h,w].
    """
    h, w = cost.shape[-2:]
    lib = native.gcp_lib() if cost.device.type == "cpu" and cost.dtype == torch.float32 else None
    if lib is not None and cost.shape[0] >= 2:
        return _aggregate_c(lib, cost, hyp, normal, K, gray, dilations, gamma, inverse, shared)
    g = gray.reshape(1, h, w)
    for r in dilations:
        g_p = F.pad(g.unsqueeze(0), (r, r, r, r), mode="replicate")[0, 0]
        num = torch.zeros_like(cost)
        den = torch.zeros_like(cost)
        for dy, dx, val, wt in gcp_neighbours(cost, hyp, normal, K, r, inverse, shared):
            a = torch.exp(-(g_p[r + dy * r: r + dy * r + h, r + dx * r: r + dx * r + w] - g[0]).abs() / gamma)
            num.addcmul_(val, a)
            den.addcmul_(wt, a)
        cost = num.div_(den.add_(1e-6))
    return cost


def _aggregate_c(lib, cost, hyp, normal, K, gray, dilations, gamma, inverse, shared) -> torch.Tensor:
    """aggregate in C (gcp_kernels.c, one call per dilation): the same inputs, [D,h,w] out."""
    D, h, w = cost.shape
    if inverse:
        first, step = 1.0 / hyp[0], 1.0 / hyp[1] - 1.0 / hyp[0]
    else:
        first, step = hyp[0], hyp[1] - hyp[0]
    first, step = first.contiguous(), step.contiguous()
    ray = torch.cat([_ray_uv(K.unsqueeze(0), h, w)[0], torch.ones_like(cost[:1])], 0).contiguous()
    nrm = None if normal is None else normal.float().contiguous()
    g = gray.reshape(1, h, w)
    buf = torch.empty(h * w * (D + 3) + 2 * D, dtype=torch.float32)
    plain = int(normal is None and shared)
    for r in dilations:
        # the edge weights as the torch path computes them (its exp is not C's expf)
        g_p = F.pad(g.unsqueeze(0), (r, r, r, r), mode="replicate")[0, 0]
        aw = torch.stack([torch.exp(-(g_p[r + dy * r: r + dy * r + h, r + dx * r: r + dx * r + w] - g[0]).abs() / gamma)
                          for dy, dx in _OFFSETS]).float().contiguous()
        src, cost = cost.contiguous(), torch.empty_like(cost)
        lib.gcp_aggregate(src.data_ptr(), D, h, w, first.data_ptr(), step.data_ptr(),
                          None if nrm is None else nrm.data_ptr(), ray.data_ptr(), aw.data_ptr(), int(r),
                          int(inverse), plain, cost.data_ptr(), buf.data_ptr())
    return cost


# ----------------------------------------------------------------------------- normals
def _normals_local(depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Closed-form normals (reference/gomvs.md 2): plane n.X = 1 fitted by least squares over a 5x5
    window at dilation 2. depth [B,H,W], K [B,3,3] -> [B,3,H,W] unit, facing the camera.
    Zero depth contributes nothing; points are scaled by their median depth for conditioning."""
    B, H, W = depth.shape
    scale = depth[depth > 0].median() if (depth > 0).any() else depth.new_tensor(1.0)
    uv = _ray_uv(K, H, W)
    X = torch.cat([uv, torch.ones_like(depth).unsqueeze(1)], 1) * (depth / scale).unsqueeze(1)
    prods = [X[:, i] * X[:, j] for i in range(3) for j in range(i, 3)]
    ch = torch.stack(prods + [X[:, 0], X[:, 1], X[:, 2]], 1)  # [B,9,H,W]
    ker = torch.ones(9, 1, 5, 5, dtype=depth.dtype, device=depth.device)
    s = F.conv2d(ch, ker, padding=4, dilation=2, groups=9)
    a00, a01, a02, a11, a12, a22, b0, b1, b2 = s.unbind(1)
    A = torch.stack([a00, a01, a02, a01, a11, a12, a02, a12, a22], -1).view(B, H, W, 3, 3)
    bad = torch.linalg.det(A).abs() < 1e-5
    A = torch.where(bad[..., None, None], torch.eye(3, dtype=A.dtype, device=A.device), A)
    n = torch.linalg.solve(A, torch.stack([b0, b1, b2], -1).unsqueeze(-1)).squeeze(-1)
    n = F.normalize(n.permute(0, 3, 1, 2), dim=1)
    ray = torch.cat([uv, torch.ones_like(uv[:, :1])], 1)
    flip = (n * ray).sum(1, keepdim=True) > 0
    return torch.where(flip, -n, n)


def normals(depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """depth [H,W], K [3,3] -> [3,H,W]: the normals helper's closed form when present."""
    if normals_from_depth is not None:
        return normals_from_depth(depth.unsqueeze(0), K.unsqueeze(0), max_depth_jump=0.05)[0]
    return _normals_local(depth.unsqueeze(0), K.unsqueeze(0))[0]
