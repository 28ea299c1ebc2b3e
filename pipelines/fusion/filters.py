"""The fusion filters as plain tensor functions (shared/reference/gomvs.md, sections 3.4-3.6).

Everything here works on the *candidate* pixels of one reference view, flattened to [N], so the
cost of a check is proportional to the pixels that survived the photometric mask, and on torch
tensors, so the same code runs on CPU or CUDA.

Conventions: cameras are (K [3,3] at the depth map's resolution, E [4,4] world->camera); pixel
(x, y) back-projects through K^-1 [x, y, 1] (integer pixels, no half-pixel shift); depth is z-depth,
0 = none. Sampling a source depth map at a sub-pixel position is bilinear with zeros outside the
image, i.e. what cv2.remap(INTER_LINEAR, BORDER_CONSTANT) does in the release scripts.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch
import torch.nn.functional as F


# ----------------------------------------------------------------------------- photometric
def photometric_mask(depth: np.ndarray, conf: np.ndarray | None, conf_thresh: float,
                     stage_confs: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
                     stage_thresh: tuple[float, float, float] | None = None) -> np.ndarray:
    """Pixels [H,W] bool with a depth estimate that pass the confidence test.

    ``conf`` is the product of the stage confidences (``confidence/XXXXXXXX.pfm``), kept where
    ``conf > conf_thresh``. With ``stage_thresh = (t0, t1, t2)`` the release's dynamic-fusion test is
    applied instead, in the release's own order so that its per-scene table means what it meant
    there: ``conf_3 > t2 and conf_1 > t1 and conf_2 > t0`` (``stage_confs = (conf_1, conf_2, conf_3)``).
    """
    mask = np.isfinite(depth) & (depth > 0)
    if stage_thresh is not None and stage_confs is not None:
        c1, c2, c3 = stage_confs
        t0, t1, t2 = stage_thresh
        return mask & (c3 > t2) & (c1 > t1) & (c2 > t0)
    if conf is not None:
        mask &= conf > conf_thresh
    return mask


# ----------------------------------------------------------------------------- reprojection
def _to_grid(h: int, w: int) -> np.ndarray:
    """Pixel (integer-centre) homogeneous coords -> grid_sample's align_corners=True [-1, 1] coords."""
    return np.array([[2.0 / max(w - 1, 1), 0, -1], [0, 2.0 / max(h - 1, 1), -1], [0, 0, 1]])


def pair_transforms(K_ref: np.ndarray, E_ref: np.ndarray, K_src: np.ndarray, E_src: np.ndarray,
                    src_hw: tuple[int, int]) -> tuple[torch.Tensor, ...]:
    """The two affine maps of the forward-backward check, folded once per pair (float64 -> float32).

    forward:  ref pixel (x, y) with depth d  ->  (gx z, gy z, z) = A [x d, y d, d] + a, where (gx, gy)
              is the source position in grid_sample coordinates (the normalisation is folded in);
    backward: grid position and sampled source depth d_s -> (x' z', y' z', z') = B [gx d_s, gy d_s, d_s] + b,
              the source point carried back into the reference camera (z' its depth there).
    So a whole check costs two 3x3 multiplies per pixel instead of four matrix chains.
    """
    rel = E_src @ np.linalg.inv(E_ref)  # ref camera -> src camera
    R, t = rel[:3, :3], rel[:3, 3]
    S = _to_grid(*src_hw)
    A = S @ K_src @ R @ np.linalg.inv(K_ref)
    a = S @ K_src @ t
    B = K_ref @ R.T @ np.linalg.inv(K_src) @ np.linalg.inv(S)
    b = -K_ref @ R.T @ t
    f = lambda m: torch.from_numpy(np.ascontiguousarray(m, dtype=np.float32))  # noqa: E731
    return f(A), f(a[:, None]), f(B), f(b[:, None])


def sample(image: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
    """Bilinear sample of ``image`` [C,H,W] at grid [N,2] (align_corners=True coordinates, zeros
    outside: the same as cv2.remap INTER_LINEAR / BORDER_CONSTANT at pixel positions) -> [C,N]."""
    c = image.shape[0]
    out = F.grid_sample(image[None], grid.view(1, 1, -1, 2), mode="bilinear", padding_mode="zeros",
                        align_corners=True)
    return out.view(c, -1)


class Reprojection(NamedTuple):
    """What :func:`reproject` measures for N reference pixels in one source view (each [N])."""

    ep2: torch.Tensor
    """squared forward-backward pixel error (inf behind the source camera)"""
    ed2: torch.Tensor
    """squared relative depth error"""
    depth: torch.Tensor
    """the source's depth carried into the reference camera, d'"""
    par2: torch.Tensor | None = None
    """squared parallax (only with ``parallax``)"""
    seen_past: torch.Tensor | None = None
    """bool: the source sees through the point (only with ``seen_past``)"""


def reproject(xyd: torch.Tensor, neg_xy: torch.Tensor, inv_d: torch.Tensor, depth_src: torch.Tensor, mats,
              parallax: bool = False, seen_past: float | None = None) -> Reprojection:
    """Forward-backward reprojection of N reference pixels through one source view.

    xyd: [3,N] = (x d, y d, d) of reference pixels (x, y) with depth d; neg_xy: [2,N] = (-x, -y);
    inv_d: [N] = 1/d; depth_src: [Hs,Ws]; mats: :func:`pair_transforms`.
    Returns a :class:`Reprojection`: the squared pixel error e_p^2 [N], the squared relative depth
    error e_d^2 [N] and the source depth carried into the reference camera d' [N] (MVSNet
    ``reproject_with_depth``).
    Squares avoid sqrt/abs passes; points behind the source camera get e_p^2 = inf.
    With ``parallax`` also ``par2``, the squared parallax [N]: how many source pixels the point moves per
    unit of log-depth along the reference ray, (d du/dd)^2 + (d dv/dd)^2.
    With ``seen_past`` = m also ``seen_past``, a bool [N]: the source's depth at the point's pixel is more
    than (1 + m) times the point's depth in that camera, i.e. the source sees through the point.
    """
    A, a, B, b = mats
    p = torch.addmm(a, A, xyd)  # [3,N]
    iz = p[2].reciprocal()
    grid = torch.stack([p[0] * iz, p[1] * iz], -1)  # [N,2]
    if parallax:
        # p = d m + a with m = A [x, y, 1], so d d(p0/p2)/dd = (p0 a2 - a0 p2) / p2^2 (grid units;
        # one grid unit is (Ws - 1) / 2 source pixels)
        hs, ws = depth_src.shape
        iz2 = iz * iz
        px = (p[0] * a[2] - a[0] * p[2]) * iz2 * (0.5 * max(ws - 1, 1))
        py = (p[1] * a[2] - a[1] * p[2]) * iz2 * (0.5 * max(hs - 1, 1))
        par2 = torch.addcmul(px * px, py, py)
    ds = sample(depth_src[None], grid)[0]  # [N]
    # B [gx d_s, gy d_s, d_s] + b = d_s (B[:, :2] [gx, gy] + B[:, 2]) + b: no [3,N] copy is built
    q = torch.addcmul(b, torch.addmm(B[:, 2:], B[:, :2], grid.T), ds)  # [3,N] = (x' z', y' z', z')
    iq = q[2].reciprocal()
    ex = torch.addcmul(neg_xy[0], q[0], iq)
    ey = torch.addcmul(neg_xy[1], q[1], iq)
    ep2 = torch.addcmul(ex * ex, ey, ey).masked_fill_(p[2] <= 0, float("inf"))
    ed = (q[2] - xyd[2]) * inv_d
    past = ((ds > p[2] * (1.0 + seen_past)) & (p[2] > 0)) if seen_past is not None else None
    return Reprojection(ep2, ed * ed, q[2], par2 if parallax else None, past)


# ----------------------------------------------------------------------------- geometric tests
def level_index(ep2: torch.Tensor, ed2: torch.Tensor, pix_base: float, depth_base: float, max_level: int,
                par2: torch.Tensor | None = None, depth_cap: float = 0.0) -> torch.Tensor:
    """floor(r) clamped to max_level, r = max(e_p / pix_base, e_d / depth_base): [N] int64.

    A pair is consistent at level i (e_p < i pix_base and e_d < i depth_base, the release's nested
    masks i = 2..10) iff r < i iff floor(r) + 1 <= i. So one number per pair says at which levels
    it counts, and the release's nine masks per pair become one histogram update
    (:func:`dynamic_keep`). Index max_level means "consistent at no level". For the standard check use
    pix_base = reproj_px, depth_base = rel_depth, max_level = 1: index 0 = consistent.

    Parallax-aware (``par2`` the squared parallax of :func:`reproject`, ``depth_cap`` > depth_base):
    the depth base becomes clamp(pix_base / parallax, depth_base, depth_cap), i.e. a level asks no
    finer depth agreement than its own pixel tolerance can see in that source. On a wide baseline
    (DTU: hundreds of pixels per unit log-depth) that is the release's depth_base; on a video's
    narrow one (10-60 px) 1/1300 of depth is a hundredth of a pixel, finer than any matcher, and
    the release's test rejects right depth. The cap keeps a source with almost no parallax (no
    depth information) from confirming any depth.
    """
    if par2 is not None and depth_cap > depth_base:
        base2 = (pix_base * pix_base / par2.clamp(min=1e-12)).clamp_(depth_base ** 2, depth_cap ** 2)
        r2 = torch.maximum(ep2 * (1.0 / pix_base ** 2), ed2 / base2)
    else:
        r2 = torch.maximum(ep2 * (1.0 / pix_base ** 2), ed2 * (1.0 / depth_base ** 2))
    r2 = torch.nan_to_num_(r2, nan=float("inf"))
    return r2.sqrt_().clamp_(max=max_level).long()  # truncation = floor for r >= 0


def dynamic_keep(hist: torch.Tensor, thres_view: int, one_source: torch.Tensor | None = None,
                 one_level: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    """Dynamic consistency decision from hist [L+1, N] (row k = pairs with floor(r) = k).

    count_i (sources consistent at level i) = rows 0..i-1 summed. Kept where the count at the
    loosest level L >= thres_view, or count_i >= i at any level i = 2..L (reference 3.5; count_i can
    never reach i above the number of sources, so looping to L matches the release's 2..n_src).
    ``one_source`` (bool [N]) adds count_l >= 1 at level l = ``one_level`` (one source within l pix_base
    and l depth_base) where it is True: the release needs two sources, so surface that only two views
    see could never be kept (FuseConf.dyn_two_view, dyn_two_view_level; the stage passes "no source
    sees through the point").
    Returns (keep [N] bool, count at the loosest level [N] float).
    """
    L = hist.shape[0] - 1
    count = hist[0] + hist[1]  # level 2
    keep = count >= 2
    for i in range(3, L + 1):
        count = count + hist[i - 1]
        keep |= count >= i
    keep |= count >= thres_view
    if one_source is not None:
        keep |= (hist[:one_level].sum(0) >= 1) & one_source
    return keep, count


# ----------------------------------------------------------------------------- DTU 3-D distance ("o3d")
def world_points(depth: torch.Tensor, K: np.ndarray, E: np.ndarray) -> torch.Tensor:
    """Depth [H,W] -> world XYZ image [3,H,W]; zero depth gives the camera centre, as in the release
    (so bilinear samples that touch a pixel without depth land far from the surface and fail)."""
    h, w = depth.shape
    dev = depth.device
    ys, xs = torch.meshgrid(torch.arange(h, device=dev, dtype=torch.float32),
                            torch.arange(w, device=dev, dtype=torch.float32), indexing="ij")
    Kinv = torch.from_numpy(np.linalg.inv(K).astype(np.float32)).to(dev)
    cam = torch.einsum("ij,jhw->ihw", Kinv, torch.stack([xs, ys, torch.ones_like(xs)])) * depth
    Einv = np.linalg.inv(E)
    R = torch.from_numpy(Einv[:3, :3].astype(np.float32)).to(dev)
    t = torch.from_numpy(Einv[:3, 3].astype(np.float32)).to(dev)
    return torch.einsum("ij,jhw->ihw", R, cam) + t[:, None, None]


def o3d_distance(points: torch.Tensor, K: np.ndarray, E: np.ndarray, xyz_img: torch.Tensor,
                 release_sampling: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
    """Project world points [3,N] into a view and sample its XYZ image [3,H,W] bilinearly.

    Returns (squared 3-D distance [N], sampled points [3,N]); points outside the view or behind it
    get inf. ``release_sampling`` reproduces GeoMVSNet's half-pixel slip (grid normalised with
    (W-1)/2 but sampled with align_corners=False), for comparisons with the release only.
    """
    _, h, w = xyz_img.shape
    P = _to_grid(h, w) @ K @ E[:3]
    P = torch.from_numpy(P.astype(np.float32)).to(points.device)
    p = torch.addmm(P[:, 3:], P[:, :3], points)  # [3,N]
    iz = p[2].reciprocal()
    grid = torch.stack([p[0] * iz, p[1] * iz], -1)
    if release_sampling:
        q = F.grid_sample(xyz_img[None], grid.view(1, 1, -1, 2), mode="bilinear", padding_mode="zeros",
                          align_corners=False).view(3, -1)
    else:
        q = sample(xyz_img, grid)
    diff = q - points
    dist2 = (diff * diff).sum(0)
    outside = (p[2] <= 0) | (grid.abs().amax(1) > 1.0)
    return dist2.masked_fill_(outside, float("inf")), q


# ----------------------------------------------------------------------------- normals
def normals_at(depth: torch.Tensor, K: np.ndarray, idx: torch.Tensor) -> torch.Tensor:
    """Camera-frame unit normals [3,N] at flat pixel indices idx [N] of a depth map [H,W]: cross
    product of the central differences of the back-projected neighbours (one-sided where a
    neighbour has no depth), turned to face the camera (n . ray < 0); an isolated pixel gets the
    direction back to the camera."""
    h, w = depth.shape
    Kinv = torch.from_numpy(np.linalg.inv(K).astype(np.float32)).to(depth.device)
    flat = depth.reshape(-1)
    y, x = idx // w, idx % w

    def point(yy, xx):
        d = flat[yy * w + xx]
        pix = torch.stack([xx.float(), yy.float(), torch.ones_like(d)])
        return (Kinv @ pix) * d, d > 0

    c, _ = point(y, x)
    side = []
    for dy, dx in ((0, 1), (1, 0)):
        pp, okp = point((y + dy).clamp(max=h - 1), (x + dx).clamp(max=w - 1))
        pm, okm = point((y - dy).clamp(min=0), (x - dx).clamp(min=0))
        pp = torch.where(okp, pp, c)  # one-sided difference next to a hole
        pm = torch.where(okm, pm, c)
        side.append(pp - pm)
    a, b = side
    n = torch.stack([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])
    norm = (n * n).sum(0).sqrt()
    n = n / norm.clamp(min=1e-12)
    view = -c / (c * c).sum(0).sqrt().clamp(min=1e-12)
    n = torch.where(norm > 1e-12, n, view)  # an isolated pixel: face the camera
    return torch.where((n * c).sum(0) > 0, -n, n)
