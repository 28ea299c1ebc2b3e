"""Geometrically consistent propagation (GCP), the operator inside every GoConv3D (gomvs.md 1.7).

For each output pixel p (input pixel s*p with stride s) and each of its 3x3 neighbours j, the
centre's hypothesis k is carried along the plane through the centre's 3-D point whose normal is
the *neighbour's* normal: d_kj = rho_j * hyp[k, centre], with

    rho_j = (n_j . [u_c, v_c, 1]) / (n_j . [u_j, v_j, 1]),   u = (x - cx) / fx, v = (y - cy) / fy.

The neighbour's cost at that depth is read from its *own* hypothesis list by a fractional index
idx_kj = (d_kj - hyp_j[0]) / (hyp_j[1] - hyp_j[0]) and linear interpolation along depth; an index
outside [0, D-1] reads zero, fading linearly over one interval (grid_sample's zero padding). The
9 samples of every input channel c land in output channel c*9 + j, so a (3,1,1) conv over C*9
channels realises the spatial 3x3 footprint (the "aggregation conv").

Official details kept exactly: replicate padding of hypotheses, normals and pixel coordinates at the
border; |denominator| < 1e-8 -> sign * 1e-8 and a non-finite ratio -> 1.0 (fronto-parallel
fallback); neighbour pixels are integer positions (so no spatial interpolation).

Shapes: x [B,C,D,h,w] cost/feature volume, hyp [B,D,h,w] per-pixel hypotheses, normal [B,3,h,w]
(any scale or sign), K [B,3,3] at the (h, w) resolution, output [B,C*9,D,h',w'], h' = ceil(h/s).

Three implementations with the same result:
- :func:`gcp_sample_reference`: the official formulation (one 5-D grid_sample, materialised 9x
  tensor). Used as the conformance reference and the "official-style" benchmark path.
- :func:`gcp_sample`: gather + lerp along depth, optionally for a band of output rows.
- :func:`gcp_conv`: sample + aggregation conv in row bands, so the 9x tensor never exists for the
  whole volume (peak memory bounded by ``max_elems``). Exact, because the conv is 1x1 spatially.
- :func:`gcp_fast.gcp_conv_fast` (gcp_fast.py): the network's default ("banded") path; same operator
  with pixel-major volumes, cache-sized bands and a GEMM, ~2-3x faster than :func:`gcp_conv` on CPU.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["depth_ratio", "gcp_index", "gcp_sample", "gcp_sample_reference", "gcp_conv", "neighbour_coords"]

K2 = 9  # 3x3 window, index j = dy*3 + dx, centre 4
CENTRE = 4
# Default budget for one band of the gathered tensor (elements); ~256 MB in fp32.
DEFAULT_MAX_ELEMS = 64 * 1024 * 1024


def _out_size(n: int, stride: int) -> int:
    # Conv with k=3, pad=1: floor((n + 2 - 3) / s) + 1.
    return (n - 1) // stride + 1


def index_taps_(idx: Tensor, h0: Tensor, h1: Tensor, inverse: bool, d: int) -> tuple[Tensor, Tensor]:
    """Propagated depths -> (floor index, fraction) into each neighbour's own hypothesis list, in place.

    idx holds d_kj = rho_j * hyp_c[k]; h0, h1 are the neighbour's first two hypotheses (broadcast).
    Official formula and order: (d_kj - h0) / (h1 - h0), or the same in 1/d for inverse-depth lists.
    Non-finite indices and anything beyond one step outside [0, D-1] become -1 or D (zero weight).
    """
    if inverse:
        idx.reciprocal_().sub_(1.0 / h0).div_(1.0 / h1 - 1.0 / h0)
    else:
        idx.sub_(h0).div_(h1 - h0)
    torch.nan_to_num_(idx, nan=-1.0, posinf=float(d), neginf=-1.0).clamp_(-1.0, float(d))
    f = idx.floor()
    return f, idx.sub_(f)


def neighbour_coords(n: int, stride: int, start: int = 0, stop: int | None = None,
                     device=None) -> Tensor:
    """Replicate-clamped input coordinates of the 3 window taps per output position: [3, n_out]."""
    stop = _out_size(n, stride) if stop is None else stop
    centre = torch.arange(start, stop, device=device) * stride
    taps = centre[None, :] + torch.arange(-1, 2, device=device)[:, None]
    return taps.clamp_(0, n - 1)


def _windows(t: Tensor, stride: int, r0: int = 0, r1: int | None = None) -> Tensor:
    """3x3 windows of t [B,C,h,w] with replicate padding: [B,C,9,r,w'] for output rows r0..r1."""
    _, _, h, w = t.shape
    rows = neighbour_coords(h, stride, r0, r1, t.device)  # [3, r]
    cols = neighbour_coords(w, stride, device=t.device)  # [3, w']
    # t[..., rows[dy]][..., cols[dx]] for every (dy, dx): [B,C,3,r,3,w'] -> [B,C,9,r,w'].
    g = t[:, :, rows[:, :, None, None], cols[None, None, :, :]]  # [B,C,3,r,3,w']
    return g.permute(0, 1, 2, 4, 3, 5).reshape(t.shape[0], t.shape[1], K2, rows.shape[1], cols.shape[1])


def _pixel_uv(K: Tensor, h: int, w: int) -> Tensor:
    """Normalised ray coordinates [B,2,h,w]: u = (x - cx)/fx, v = (y - cy)/fy (integer pixels)."""
    K = K.to(torch.float32)
    x = torch.arange(w, dtype=torch.float32, device=K.device)
    y = torch.arange(h, dtype=torch.float32, device=K.device)
    fx, fy, cx, cy = (K[:, 0, 0, None, None], K[:, 1, 1, None, None], K[:, 0, 2, None, None], K[:, 1, 2, None, None])
    u = ((x[None, None, :] - cx) / fx).expand(-1, h, w)
    v = ((y[None, :, None] - cy) / fy).expand(-1, h, w)
    return torch.stack([u, v], 1)


def depth_ratio(normal: Tensor, K: Tensor, stride: int = 1, r0: int = 0, r1: int | None = None) -> Tensor:
    """rho_j for every output pixel and neighbour: [B,9,h',w'] (rows r0..r1 of the output if given).

    normal [B,3,h,w] (scale/sign free), K [B,3,3] at (h, w). Computed in float32.
    """
    b, _, h, w = normal.shape
    uv = _pixel_uv(K, h, w)
    pos = torch.cat([uv, torch.ones_like(uv[:, :1])], 1)  # [B,3,h,w]
    n_u = _windows(normal.to(torch.float32), stride, r0, r1)  # [B,3,9,r,w']
    pos_u = _windows(pos, stride, r0, r1)  # [B,3,9,r,w']
    centre = pos_u[:, :, CENTRE:CENTRE + 1]
    num = (n_u * centre).sum(1)
    den = (n_u * pos_u).sum(1)
    # Official guard: tiny denominators keep their sign (sign(0) = 0 -> NaN -> fallback 1).
    den = torch.where(den.abs() < 1e-8, torch.sign(den) * 1e-8, den)
    ratio = num / den
    return torch.where(torch.isfinite(ratio), ratio, torch.ones_like(ratio))


def gcp_index(hyp: Tensor, ratio: Tensor, stride: int = 1, inverse: bool = False,
              r0: int = 0, r1: int | None = None) -> Tensor:
    """Fractional index of each propagated hypothesis in the neighbour's list: [B,D,9,r,w'].

    hyp [B,D,h,w]; ratio [B,9,r,w'] from :func:`depth_ratio` (same rows). Linear hypotheses give
    (d - h_j[0]) / (h_j[1] - h_j[0]); ``inverse=True`` computes it in 1/d, exact for hypotheses
    spaced uniformly in inverse depth. Float32 always (depths in bf16 would be off by whole bins).
    """
    hyp = hyp.to(torch.float32)
    hyp_u = _windows(hyp, stride, r0, r1)  # [B,D,9,r,w']
    d_hat = ratio[:, None] * hyp_u[:, :, CENTRE:CENTRE + 1]  # [B,D,9,r,w']
    first, second = hyp_u[:, 0:1], hyp_u[:, 1:2]
    if inverse:
        return (1.0 / d_hat - 1.0 / first) / (1.0 / second - 1.0 / first)
    return (d_hat - first) / (second - first)


def pad_depth(x: Tensor) -> Tensor:
    """x [B,C,D,h,w] -> rows of C channels [B*(D+3)*h*w, C] with zero depth slices at -1, D, D+1.

    The zero slices realise grid_sample's zero padding: with the index clamped to [-1, D] both
    taps fall inside the padded volume and no per-tap range masks are needed.
    """
    b, c, d, h, w = x.shape
    xp = x.new_zeros((b, d + 3, h, w, c))
    xp[:, 1:d + 1] = x.permute(0, 2, 3, 4, 1)
    return xp.view(-1, c)


def _gather_jc(x: Tensor, hyp: Tensor, normal: Tensor, K: Tensor, stride: int, inverse: bool,
               r0: int, r1: int, xp: Tensor | None = None) -> Tensor:
    """The GCP gather for output rows r0..r1 in the layout the fast conv wants: physically
    [B,D,r,w',9,C] (neighbour-major channels j*C + c), returned as a [B,9*C,D,r,w'] channels_last_3d view.

    x is read as rows of C channels (``xp`` = :func:`pad_depth` of x, reusable across bands), so each
    depth tap is one index_select of contiguous C-vectors, and the interpolation one lerp. The index
    keeps the official formula's operation order (the division by the tiny hypothesis step
    amplifies rounding).
    """
    b, c, d, h, w = x.shape
    xp = pad_depth(x) if xp is None else xp
    rows = neighbour_coords(h, stride, r0, r1, x.device)
    cols = neighbour_coords(w, stride, device=x.device)
    nr, nc = rows.shape[1], cols.shape[1]
    ratio = depth_ratio(normal, K, stride, r0, r1).permute(0, 2, 3, 1).contiguous()[:, None]  # [B,1,r,w',9]
    hyp = hyp.to(torch.float32)
    centre = hyp[:, :, rows[1]][:, :, :, cols[1]][..., None]  # [B,D,r,w',1]
    first = hyp[:, 0:2, rows[:, :, None, None], cols[None, None, :, :]]  # [B,2,3,r,3,w']
    first = first.permute(0, 1, 3, 5, 2, 4).reshape(b, 2, nr, nc, K2)  # [B,2,r,w',9]
    h0, h1 = first[:, 0:1], first[:, 1:2]
    idx = ratio * centre  # propagated depth d_kj, [B,D,r,w',9]
    f, w1 = index_taps_(idx, h0, h1, inverse, d)  # w1: fraction towards the second tap (float32)
    # Flat row of the first tap (padded depth index f + 1) and of the second (one depth slice on).
    sp = (rows[:, None, :, None] * w + cols[None, :, None, :]).reshape(K2, nr, nc).permute(1, 2, 0)
    # int32 rows halve the index traffic (the padded volume has far fewer than 2**31 rows).
    itype = torch.int32 if b * (d + 3) * h * w < 2**31 - 1 else torch.int64
    off = ((torch.arange(b, device=x.device) * (d + 3) + 1).view(b, 1, 1, 1, 1) * (h * w) + sp).to(itype)
    t0 = f.to(itype).mul_(h * w).add_(off)
    del f, idx
    v = xp.index_select(0, t0.view(-1))
    if x.dtype == torch.float32 or c == 1:
        w1 = w1.view(-1, 1).to(x.dtype)
    else:
        # Half-precision lerp with a broadcast weight is ~3x slower on CPU than with a full one;
        # casting straight into a full [N, C] weight costs one pass and wins it back.
        w1 = torch.empty_like(v).copy_(w1.view(-1, 1).expand(-1, c))
    v.lerp_(xp.index_select(0, t0.add_(h * w).view(-1)), w1)
    return v.view(b, d, nr, nc, K2 * c).permute(0, 4, 1, 2, 3)


def jc_weight(weight: Tensor, c: int) -> Tensor:
    """Aggregation-conv weight reordered from channel c*9+j (official) to j*C+c (the fast layout)."""
    co = weight.shape[0]
    return weight.view(co, c, K2, *weight.shape[2:]).transpose(1, 2).reshape(co, K2 * c, *weight.shape[2:])


def gcp_sample(x: Tensor, hyp: Tensor, normal: Tensor, K: Tensor, stride: int = 1, inverse: bool = False,
               r0: int = 0, r1: int | None = None) -> Tensor:
    """GCP-gathered volume [B,C*9,D,r,w'] (channel c*9+j, official order), output rows r0..r1.

    Gather + linear interpolation along depth; equals :func:`gcp_sample_reference` up to float rounding.
    """
    b, c, d, h, w = x.shape
    r1 = _out_size(h, stride) if r1 is None else r1
    g = _gather_jc(x, hyp, normal, K, stride, inverse, r0, r1)  # [B,9C,D,r,w'], channel j*C+c
    g = g.reshape(b, K2, c, d, r1 - r0, g.shape[-1]).transpose(1, 2)
    return g.reshape(b, c * K2, d, r1 - r0, g.shape[-1])


def gcp_sample_reference(x: Tensor, hyp: Tensor, normal: Tensor, K: Tensor, stride: int = 1,
                         inverse: bool = False) -> Tensor:
    """The official formulation: one 5-D grid_sample over a [B, D*9, h', w', 3] grid. [B,C*9,D,h',w']."""
    b, c, d, h, w = x.shape
    ho, wo = _out_size(h, stride), _out_size(w, stride)
    ratio = depth_ratio(normal, K, stride)
    idx = gcp_index(hyp, ratio, stride, inverse)  # [B,D,9,h',w']
    rows = neighbour_coords(h, stride, device=x.device).to(torch.float32)  # [3,h']
    cols = neighbour_coords(w, stride, device=x.device).to(torch.float32)  # [3,w']
    ys = rows[:, None, :, None].expand(3, 3, ho, wo).reshape(K2, ho, wo)
    xs = cols[None, :, None, :].expand(3, 3, ho, wo).reshape(K2, ho, wo)
    gx = (xs / ((w - 1) / 2) - 1).expand(b, d, K2, ho, wo) if w > 1 else torch.zeros(b, d, K2, ho, wo)
    gy = (ys / ((h - 1) / 2) - 1).expand(b, d, K2, ho, wo) if h > 1 else torch.zeros(b, d, K2, ho, wo)
    gz = idx / ((d - 1) / 2) - 1
    grid = torch.stack([gx.to(gz), gy.to(gz), gz], -1).reshape(b, d * K2, ho, wo, 3)
    out = F.grid_sample(x, grid.to(x.dtype), mode="bilinear", padding_mode="zeros", align_corners=True)
    out = out.view(b, c, d, K2, ho, wo).permute(0, 1, 3, 2, 4, 5)
    return out.reshape(b, c * K2, d, ho, wo)


def gcp_conv(x: Tensor, hyp: Tensor, normal: Tensor, K: Tensor, weight: Tensor, stride: int = 1,
             inverse: bool = False, max_elems: int | None = DEFAULT_MAX_ELEMS,
             channels_last: bool = True) -> Tensor:
    """GCP followed by the aggregation conv (weight [C_out, C*9, 3, 1, 1], depth padding 1): [B,C_out,D,h',w'].

    The gathered 9x tensor is built one band of output rows at a time, at most ``max_elems``
    elements each (None = whole volume at once), and the (3,1,1) conv applied per band; the result
    is the same as conv3d(gcp_sample(...)) because the conv has no spatial extent. The gathered band
    is channels_last_3d (neighbour-major channels, weight reordered to match); ``channels_last``
    also keeps x in that layout for the next layer (False returns a contiguous result).
    """
    b, c, d, h, w = x.shape
    ho, wo = _out_size(h, stride), _out_size(w, stride)
    xp = pad_depth(x)
    wj = jc_weight(weight, c)
    per_row = b * c * K2 * d * wo * 2  # the band plus its index/weight temporaries
    band = ho if max_elems is None else max(1, min(ho, max_elems // max(per_row, 1)))
    fmt = torch.channels_last_3d if channels_last else torch.contiguous_format
    if band >= ho:
        return F.conv3d(_gather_jc(x, hyp, normal, K, stride, inverse, 0, ho, xp), wj,
                        padding=(1, 0, 0)).contiguous(memory_format=fmt)
    out = torch.empty((b, weight.shape[0], d, ho, wo), dtype=x.dtype, device=x.device, memory_format=fmt)
    for r0 in range(0, ho, band):
        r1 = min(ho, r0 + band)
        g = _gather_jc(x, hyp, normal, K, stride, inverse, r0, r1, xp)
        out[:, :, :, r0:r1] = F.conv3d(g, wj, padding=(1, 0, 0))
        del g
    return out
