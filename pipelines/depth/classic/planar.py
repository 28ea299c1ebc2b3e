"""Planar priors for weakly textured surfaces (ACMP-style completion after pass 2).

Where a surface has too little texture for any window to match, no view gets a depth that its
sources agree with, but the textured points around it (edges, corners, markings) usually do. ACMP
(Xu & Tao 2020) triangulates such confident points in each image and takes the plane of each
triangle as a prior for the pixels inside it. Here the prior is a candidate:

1. anchors: in every c x c cell of the image the confident pixel nearest the cell centre
   (c ~ 1/40 of the shorter side), so the triangulation is uniform and small (~1-2 k points);
2. Delaunay triangulation of the anchors in the image (scipy.spatial, the well-kept implementation);
   the plane of a triangle through its three 3-D points gives, at each pixel inside it, a depth
   that is exact for a planar surface: inverse depth is affine in the pixel coordinates on a plane,
   so the affine 1/d through the three vertices is the ray-plane intersection; the triangles are
   rasterised into a triangle-id image to find each pixel's plane;
3. triangles that cannot be one surface are dropped: longer than `max_edge` of the image's larger
   side, or seen at a grazing angle (|cos| of the plane normal against the viewing ray under
   `min_cos`: a triangle bridging a depth step stands nearly along the rays).

mvs.refine scores the candidate against the pixel's current depth (photometric cost with a wider
window plus geometric consistency with the sources) and decides. Shapes: h x w the reference view.
"""

from __future__ import annotations

import numpy as np
import torch


def anchors(mask: torch.Tensor, cell: int) -> torch.Tensor:
    """Per c x c cell the masked pixel nearest the cell centre: [N,2] (x, y) long (N = cells with one).

    mask [h,w] bool. Cells at the right/bottom edge that do not fit whole are left out (at most
    cell-1 pixels of border)."""
    h, w = mask.shape
    hc, wc = h // cell, w // cell
    m = mask[: hc * cell, : wc * cell].reshape(hc, cell, wc, cell).permute(0, 2, 1, 3).reshape(hc, wc, cell * cell)
    o = torch.arange(cell, device=mask.device, dtype=torch.float32) - (cell - 1) / 2
    dist = (o.view(cell, 1) ** 2 + o.view(1, cell) ** 2).reshape(-1)  # in-cell offset, row-major
    score = torch.where(m, -dist, torch.full_like(dist, -1e9))
    idx = score.argmax(-1)  # [hc,wc]
    ok = m.any(-1)
    cy, cx = torch.meshgrid(torch.arange(hc, device=mask.device), torch.arange(wc, device=mask.device), indexing="ij")
    y = cy * cell + idx // cell
    x = cx * cell + idx % cell
    return torch.stack([x[ok], y[ok]], -1)


def plane_depth(depth: torch.Tensor, mask: torch.Tensor, K: torch.Tensor, want: torch.Tensor, cell: int,
                max_edge: float = 0.25, min_cos: float = 0.15) -> torch.Tensor:
    """Depth of the triangulated confident surface at the pixels `want`: [h,w] (0 = no plane there).

    depth [h,w] the view's depth, mask [h,w] bool which of it is trusted (anchors come from it),
    K [3,3], want [h,w] bool the pixels that need a prior. max_edge: longest triangle side as a
    share of max(h, w); min_cos: see the module docstring.
    """
    from scipy.spatial import Delaunay, QhullError

    h, w = depth.shape
    out = torch.zeros_like(depth)
    pts = anchors(mask, cell)
    if len(pts) < 3 or not bool(want.any()):
        return out
    xy = pts.cpu().numpy().astype(np.float64)
    d = depth[pts[:, 1], pts[:, 0]].double().cpu().numpy()
    try:
        tri = Delaunay(xy)
    except (QhullError, ValueError):  # all anchors on a line: no triangle
        return out
    simp = tri.simplices  # [T,3]
    Kd = K.double().cpu().numpy()
    rays = np.linalg.solve(Kd, np.c_[xy, np.ones(len(xy))].T).T  # [N,3] K^-1 [x,y,1]
    P = rays * d[:, None]  # camera-frame points
    a, b, c = P[simp[:, 0]], P[simp[:, 1]], P[simp[:, 2]]
    n = np.cross(b - a, c - a)
    n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-30
    centre = (a + b + c) / 3
    cos = np.abs((n * centre).sum(1)) / (np.linalg.norm(centre, axis=1) + 1e-30)
    q = xy[simp]  # [T,3,2]
    edge = np.max(np.linalg.norm(q - np.roll(q, 1, axis=1), axis=2), axis=1)
    e1, e2 = q[:, 1] - q[:, 0], q[:, 2] - q[:, 0]
    area2 = np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    good = (cos >= min_cos) & (edge <= max_edge * max(h, w)) & (area2 >= 1.0)  # no slivers: solvable
    if not good.any():
        return out
    # On a plane 1/d is affine in the pixel: 1/d = a x + b y + c per triangle, from its 3 vertices.
    A = np.concatenate([q, np.ones((len(simp), 3, 1))], 2)[good]  # [G,3,3]
    coef = np.linalg.solve(A, (1.0 / d[simp[good]])[..., None])[..., 0]  # [G,3]
    # Which triangle covers each pixel: rasterised (OpenCV, one small fill per triangle: far
    # cheaper than a point-location query per pixel); shared edges go to either neighbour, whose
    # planes meet there.
    import cv2

    ids = np.full((h, w), -1, np.int32)
    for t, tri_xy in enumerate(q[good].round().astype(np.int32)):
        cv2.fillConvexPoly(ids, tri_xy, t)
    tid = torch.from_numpy(ids).to(depth.device).long()
    hit = want & (tid >= 0)
    c = torch.from_numpy(coef).to(depth.device, depth.dtype)[tid.clamp(min=0)]  # [h,w,3]
    ys, xs = torch.meshgrid(torch.arange(h, device=depth.device, dtype=depth.dtype),
                            torch.arange(w, device=depth.device, dtype=depth.dtype), indexing="ij")
    inv = c[..., 0] * xs + c[..., 1] * ys + c[..., 2]
    return torch.where(hit & (inv > 0), 1.0 / inv.clamp(min=1e-12), out)
