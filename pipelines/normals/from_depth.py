"""Surface normals from a depth map: the GoMVS closed form (reference/gomvs.md, section 2).

For every pixel the 5x5 window with dilation 2 (a 9x9 footprint) is back-projected,
X = d K^-1 [u, v, 1], and the plane n . X = 1 is fitted by least squares,
n = (A^T A)^-1 A^T 1, with A the [m, 3] matrix of the window's points. The result is
L2-normalised and flipped to face the camera (n . ray < 0).

Departures from the official ``compute_normal.py`` (which assumes dense depth):
- Holes: neighbours with no depth (0, NaN, inf or ``valid`` False) are left out of the fit, and a
  pixel gets a normal only when it has depth itself and at least ``min_valid`` valid neighbours;
  otherwise its normal is the zero vector (= invalid), never an invented one.
- Conditioning: A^T A is accumulated in float64 and the degeneracy test ``det < det_eps`` is made
  on a unit-free copy of it (points measured in pixel footprints at the window's depth), because
  the official absolute test depends on the scene units and the resolution (DTU in mm passes, a
  high-resolution metric scene would fall back everywhere). Scaling the points does not change the
  direction of the solution, only the test.
- The identity fallback (A^T A := I, i.e. n along the mean viewing ray) is kept for complete
  windows, as the official code does; a degenerate window that has holes is marked invalid instead.

Everything is vectorised: the ten window sums (count, sum X, sum X X^T) are one grouped, dilated
box convolution, and the 3x3 solve is an explicit adjugate.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["normals_from_depth", "valid_depth_mask"]

KERNEL = 5
DILATION = 2


def valid_depth_mask(depth: Tensor, valid: Tensor | None = None) -> Tensor:
    """[B,H,W] bool: finite, positive depth (and ``valid`` where given)."""
    mask = torch.isfinite(depth) & (depth > 0)
    if valid is not None:
        mask = mask & valid.to(torch.bool)
    return mask


def _window_sums(x: Tensor) -> Tensor:
    """Sum of each channel of x [B,C,H,W] over the dilated 5x5 window (zero outside the image)."""
    c = x.shape[1]
    weight = torch.ones(c, 1, KERNEL, KERNEL, dtype=x.dtype, device=x.device)
    pad = DILATION * (KERNEL // 2)
    return F.conv2d(x, weight, padding=pad, dilation=DILATION, groups=c)


def _backproject(depth: Tensor, K: Tensor) -> Tensor:
    """depth [B,H,W] (float64), K [B,3,3] -> camera-frame points [B,3,H,W] (integer pixel centres)."""
    b, h, w = depth.shape
    ys, xs = torch.meshgrid(
        torch.arange(h, dtype=depth.dtype, device=depth.device),
        torch.arange(w, dtype=depth.dtype, device=depth.device),
        indexing="ij",
    )
    pix = torch.stack([xs, ys, torch.ones_like(xs)], 0).reshape(1, 3, h * w)
    rays = torch.linalg.inv(K) @ pix  # [B,3,HW]
    return rays.reshape(b, 3, h, w) * depth[:, None]


def normals_from_depth(
    depth: Tensor,
    K: Tensor,
    valid: Tensor | None = None,
    min_valid: int = 6,
    det_eps: float = 1e-5,
    max_depth_jump: float | None = None,
    min_spread: float = 1.0,
) -> Tensor:
    """Normals of a depth map by a least-squares plane over a dilated 5x5 window.

    Args:
        depth: [B,H,W] z-depth; 0, NaN or inf = no depth.
        K: [B,3,3] intrinsics at the depth map's resolution (or [3,3], broadcast).
        valid: optional [B,H,W] bool mask of trusted depth (e.g. confidence > t).
        min_valid: fewest valid window points (of 25) a pixel needs for a normal.
        det_eps: identity-fallback threshold on the unit-free det(A^T A) (see module doc).
        max_depth_jump: if set, neighbours whose depth differs from the centre's by more than this
            fraction of it are left out (keeps normals at depth discontinuities from mixing two
            surfaces). None = the official behaviour (every neighbour with depth counts).
        min_spread: the valid neighbours' pixel offsets must spread at least this much (smallest
            eigenvalue of their 2x2 covariance, px^2) in every image direction; a window reduced to a
            1-pixel strip would give a plane that is free to spin about the strip. A full window
            has 8, an image corner 2.7.

    Returns:
        [B,3,H,W] unit normals in the camera frame (OpenCV: x right, y down, z forward), facing the
        camera (n . ray < 0); the zero vector where no normal could be fitted. Same dtype as depth.
    """
    if depth.ndim != 3:
        raise ValueError(f"depth must be [B,H,W], got {tuple(depth.shape)}")
    if K.ndim == 2:
        K = K.expand(depth.shape[0], 3, 3)
    if K.shape != (depth.shape[0], 3, 3):
        raise ValueError(f"K must be [B,3,3] matching depth's batch, got {tuple(K.shape)}")
    out_dtype = depth.dtype if depth.is_floating_point() else torch.float32
    d = depth.to(torch.float64)
    mask = valid_depth_mask(d, valid)
    d = torch.where(mask, d, torch.zeros_like(d))
    X = _backproject(d, K.to(torch.float64))  # [B,3,H,W], zero where invalid

    # Focal length in pixels (mean of fx, fy) makes the degeneracy test unit-free.
    f = 0.5 * (K[:, 0, 0].abs() + K[:, 1, 1].abs()).to(torch.float64)
    if max_depth_jump is None:
        n, m, spread = _fit(X, mask, f, det_eps)
    else:
        n, m, spread = _fit_with_jump_test(X, d, mask, f, det_eps, max_depth_jump)

    # A pixel needs its own depth and enough neighbours spread in 2D; anything less is invented.
    ok = mask & (m >= min_valid) & (spread >= min_spread)
    n = n * ok[:, None]
    return n.to(out_dtype)


def _moments(X: Tensor, w: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Window sums: count m [B,H,W], sum X [B,3,H,W], sum X X^T [B,3,3,H,W] over points weighted by w."""
    x, y, z = X.unbind(1)
    wf = w.to(X.dtype)
    chans = torch.stack([wf, x, y, z, x * x, x * y, x * z, y * y, y * z, z * z], 1) * wf[:, None]
    s = _window_sums(chans)
    m = s[:, 0]
    b = s[:, 1:4]
    sxx, sxy, sxz, syy, syz, szz = s[:, 4:].unbind(1)
    M = torch.stack([
        torch.stack([sxx, sxy, sxz], 1),
        torch.stack([sxy, syy, syz], 1),
        torch.stack([sxz, syz, szz], 1),
    ], 1)
    return m, b, M


def _solve(m: Tensor, b: Tensor, M: Tensor, fx: Tensor, full: Tensor, det_eps: float) -> Tensor:
    """Direction of (A^T A)^-1 A^T 1 per pixel, computed stably; [B,3,H,W] (not normalised).

    With mu = mean point and C = the centred covariance, A^T A = m (C + mu mu^T), and by
    Sherman-Morrison (A^T A)^-1 A^T 1 is parallel to adj(C) mu. Working with C avoids the
    cancellation of the raw moments (points sit far from the camera relative to their spread), and
    det(A^T A / m) = det(C) + mu^T adj(C) mu (matrix determinant lemma) is exact for a plane too.
    fx [B] makes the det test unit-free; full [B,H,W] marks windows with all 25 points (only those
    may take the identity fallback).
    """
    mc = m.clamp(min=1)
    mu = b / mc[:, None]
    C = M / mc[:, None, None] - mu[:, :, None] * mu[:, None, :]
    # Unit-free copy: points divided by (mean window depth / f), i.e. measured in pixel footprints.
    s = fx[:, None, None] / mu[:, 2].abs().clamp(min=1e-30)
    mu_n = mu * s[:, None]
    C = C * (s * s)[:, None, None]
    a, bb, c = C[:, 0, 0], C[:, 0, 1], C[:, 0, 2]
    e, f, i = C[:, 1, 1], C[:, 1, 2], C[:, 2, 2]
    A00, A01, A02 = e * i - f * f, c * f - bb * i, bb * f - c * e
    A11, A12, A22 = a * i - c * c, bb * c - a * f, a * e - bb * bb
    adj = torch.stack([
        torch.stack([A00, A01, A02], 1),
        torch.stack([A01, A11, A12], 1),
        torch.stack([A02, A12, A22], 1),
    ], 1)  # [B,3,3,H,W]
    n = (adj * mu_n[:, None]).sum(2)  # adj(C) @ mu
    det = a * A00 + bb * A01 + c * A02 + (n * mu_n).sum(1)
    degenerate = det < det_eps
    # Identity fallback (official): n along the mean point; only for complete windows.
    n = torch.where((degenerate & full)[:, None], mu_n, n)
    return n * (~degenerate | full)[:, None]


def _finish(n: Tensor, ray: Tensor) -> Tensor:
    """L2-normalise and flip to face the camera (n . ray < 0); zero vectors stay zero."""
    norm = n.norm(dim=1, keepdim=True)
    n = torch.where(norm > 0, n / norm.clamp(min=1e-300), torch.zeros_like(n))
    flip = (n * ray).sum(1, keepdim=True) > 0
    return torch.where(flip, -n, n)


def _offset_kernels(dtype, device) -> Tensor:
    """[5,1,5,5] window weights dx, dy, dx^2, dy^2, dx dy (pixel offsets of the dilated window)."""
    o = (torch.arange(KERNEL, dtype=dtype, device=device) - KERNEL // 2) * DILATION
    dy, dx = torch.meshgrid(o, o, indexing="ij")
    return torch.stack([dx, dy, dx * dx, dy * dy, dx * dy])[:, None]


def _spread(m: Tensor, s: Tensor) -> Tensor:
    """Smallest eigenvalue of the valid offsets' 2x2 covariance from sums s [B,5,H,W] (see above)."""
    mc = m.clamp(min=1)
    mx, my = s[:, 0] / mc, s[:, 1] / mc
    cxx, cyy, cxy = s[:, 2] / mc - mx * mx, s[:, 3] / mc - my * my, s[:, 4] / mc - mx * my
    return 0.5 * (cxx + cyy) - torch.sqrt((0.5 * (cxx - cyy)) ** 2 + cxy * cxy)


def _fit(X: Tensor, mask: Tensor, f: Tensor, det_eps: float) -> tuple[Tensor, Tensor, Tensor]:
    """Plane fit over every window by box filters; returns normals [B,3,H,W], count and spread [B,H,W]."""
    m, b, M = _moments(X, mask)
    full = m >= KERNEL * KERNEL - 0.5
    n = _solve(m, b, M, f, full, det_eps)
    pad = DILATION * (KERNEL // 2)
    offs = F.conv2d(mask[:, None].to(X.dtype), _offset_kernels(X.dtype, X.device), padding=pad, dilation=DILATION)
    return _finish(n, b), m, _spread(m, offs)


def _fit_with_jump_test(X: Tensor, d: Tensor, mask: Tensor, f: Tensor, det_eps: float,
                        jump: float) -> tuple[Tensor, Tensor, Tensor]:
    """Like _fit, but each neighbour counts only if |d_nb - d_centre| <= jump * d_centre.

    The test depends on the centre pixel, so the sums are not one box filter: accumulate the 25
    window offsets one shifted map at a time (vectorised over pixels; memory stays a few maps).
    """
    B, _, H, W = X.shape
    r = DILATION * (KERNEL // 2)
    Xp = F.pad(X, (r, r, r, r))
    dp = F.pad(d[:, None], (r, r, r, r))[:, 0]
    vp = F.pad(mask[:, None].to(X.dtype), (r, r, r, r))[:, 0] > 0.5
    m = torch.zeros_like(d)
    b = torch.zeros_like(X)
    M = X.new_zeros(B, 3, 3, H, W)
    offs = X.new_zeros(B, 5, H, W)
    for dy in range(-r, r + 1, DILATION):
        for dx in range(-r, r + 1, DILATION):
            ys, xs = slice(r + dy, r + dy + H), slice(r + dx, r + dx + W)
            dn = dp[:, ys, xs]
            w = (vp[:, ys, xs] & ((dn - d).abs() <= jump * d)).to(X.dtype)
            Xn = Xp[:, :, ys, xs] * w[:, None]
            m += w
            b += Xn
            M += Xn[:, :, None] * Xn[:, None, :]
            offs += w[:, None] * torch.tensor([dx, dy, dx * dx, dy * dy, dx * dy], dtype=X.dtype,
                                              device=X.device)[None, :, None, None]
    full = m >= KERNEL * KERNEL - 0.5
    n = _solve(m, b, M, f, full, det_eps)
    return _finish(n, b), m, _spread(m, offs)
