"""Source-view selection and per-view depth ranges from a sparse model (shared by sfm and import).

Scores follow the COLMAP -> MVSNet converters (MVSNet / CasMVSNet ``colmap2mvsnet.py``): for every
3D point seen by both views i and j, with theta the triangulation angle at the point (degrees),

    score(i, j) += exp(-(theta - theta0)^2 / (2 sigma^2)),  sigma = sigma1 if theta <= theta0 else sigma2

so pairs with many shared points at a comfortable baseline (~theta0) win, near-duplicates (theta ~ 0)
score little and wide baselines fall off slowly. Each view keeps its top ``num_src`` partners.

Depth ranges come from the z-depths of the sparse points that project into a view (not only the ones
it observed: points matched elsewhere still bound what the view sees), taken at robust percentiles
and widened by a multiplicative margin, since sparse points rarely reach the nearest and farthest
surface.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..io import Pairs

DEPTH_NUM = 192  # depth line written as `depth_min interval 192 depth_max` (MVSNet layout)


@dataclass(frozen=True)
class SelectionConf:
    """View-selection and depth-range options (recorded in the sfm/import manifest)."""

    num_src: int = 10
    """Source views kept per reference view (top scores)."""
    theta0: float = 5.0
    """Preferred triangulation angle in degrees (colmap2mvsnet)."""
    sigma1: float = 1.0
    """Fall-off width below theta0, degrees."""
    sigma2: float = 10.0
    """Fall-off width above theta0, degrees."""
    depth_percentiles: tuple[float, float] = (1.0, 99.0)
    """Percentiles of the sparse points' depths taken as the raw range (robust to stray points)."""
    depth_margin: float = 0.25
    """The raw range is widened to [lo * (1 - m), hi * (1 + m)]."""


# ----------------------------------------------------------------------------------------- scores
def track_pairs(point_index: np.ndarray, view_index: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """All (point, view_a, view_b) with a < b among the observations of each point.

    Args:
        point_index: [M] int, the point of each observation.
        view_index: [M] int, the view of each observation (one observation per point and view).
    Returns:
        (points, a, b), each [K] int, K = sum over points of L (L - 1) / 2.
    """
    order = np.lexsort((view_index, point_index))
    pt, vw = point_index[order], view_index[order]
    # Observations of one point are contiguous now; pair each with every later one of the same point.
    new = np.r_[True, pt[1:] != pt[:-1]]
    length = np.diff(np.r_[np.flatnonzero(new), len(pt)])
    end = np.repeat(np.flatnonzero(new) + length, length)
    count = end - np.arange(len(pt)) - 1
    first = np.repeat(np.arange(len(pt)), count)
    offset = np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)
    second = first + 1 + offset
    return pt[first], vw[first], vw[second]


PAIR_CHUNK = 2_000_000
"""Track pairs scored at a time. A 500-view model has 45 M of them (tracks of 35 views on average
share L (L - 1) / 2 pairs each); held at once with their rays they took 5.7 GB, in chunks ~0.3 GB."""


def pair_scores(centers: np.ndarray, points: np.ndarray, point_index: np.ndarray, view_index: np.ndarray,
                conf: SelectionConf = SelectionConf(), chunk: int = PAIR_CHUNK) -> np.ndarray:
    """Symmetric score matrix [N, N] (zero diagonal) from shared sparse points.

    Args:
        centers: [N, 3] camera centres (world).
        points: [P, 3] sparse points (world).
        point_index, view_index: [M] observations (point p seen by view v), indices into the above.
        chunk: about how many track pairs are scored at once (whole points per chunk). Chunks follow
            the points in order, so the sums are added in the same order and the result is the same
            to the last bit for any chunk size.
    """
    n = len(centers)
    scores = np.zeros((n, n), dtype=np.float64)
    if len(point_index) == 0:
        return scores
    point_index, view_index = np.asarray(point_index), np.asarray(view_index)
    order = np.lexsort((view_index, point_index))
    point_index, view_index = point_index[order], view_index[order]
    starts = np.flatnonzero(np.r_[True, point_index[1:] != point_index[:-1]])
    length = np.diff(np.r_[starts, len(point_index)])
    ends = np.cumsum(length * (length - 1) // 2)
    # Cut between points where the running pair count crosses a multiple of `chunk`.
    cuts = np.unique(np.searchsorted(ends, np.arange(chunk, ends[-1], chunk), side="left") + 1)
    bounds = np.r_[0, starts[cuts[cuts < len(starts)]], len(point_index)]
    for lo, hi in zip(bounds[:-1], bounds[1:]):
        p, a, b = track_pairs(point_index[lo:hi], view_index[lo:hi])
        ra = centers[a] - points[p]
        rb = centers[b] - points[p]
        cos = (ra * rb).sum(1) / np.maximum(np.linalg.norm(ra, axis=1) * np.linalg.norm(rb, axis=1), 1e-12)
        del ra, rb
        theta = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
        sigma = np.where(theta <= conf.theta0, conf.sigma1, conf.sigma2)
        np.add.at(scores, (a, b), np.exp(-((theta - conf.theta0) ** 2) / (2.0 * sigma**2)))
    return scores + scores.T


def select_pairs(scores: np.ndarray, view_ids: list[int], num_src: int) -> Pairs:
    """Top ``num_src`` partners with a positive score per view, best first, as pair.txt content."""
    pairs: Pairs = {}
    for i, ref in enumerate(view_ids):
        row = scores[i].copy()
        row[i] = -1.0
        order = [j for j in np.argsort(-row, kind="stable") if row[j] > 0][:num_src]
        pairs[ref] = [(view_ids[j], float(row[j])) for j in order]
    return pairs


# ----------------------------------------------------------------------------------------- depth
def depth_ranges(Ks: np.ndarray, extrinsics: np.ndarray, sizes: np.ndarray, points: np.ndarray,
                 conf: SelectionConf = SelectionConf()) -> np.ndarray:
    """Per-view (depth_min, depth_max) [N, 2] from the sparse points that project into each image.

    Args:
        Ks: [N, 3, 3] intrinsics, extrinsics: [N, 4, 4] world->camera, sizes: [N, 2] (width, height).
        points: [P, 3] world points. Views that see no point get (nan, nan).
    """
    out = np.full((len(Ks), 2), np.nan)
    lo_p, hi_p = conf.depth_percentiles
    for v in range(len(Ks)):
        cam = points @ extrinsics[v, :3, :3].T + extrinsics[v, :3, 3]
        z = cam[:, 2]
        front = z > 1e-9
        uvw = cam[front] @ Ks[v].T
        uv = uvw[:, :2] / uvw[:, 2:3]
        w, h = sizes[v]
        inside = (uv[:, 0] >= -0.5) & (uv[:, 0] < w - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] < h - 0.5)
        zs = z[front][inside]
        if len(zs) < 3:
            continue
        lo, hi = np.percentile(zs, [lo_p, hi_p])
        out[v] = lo * (1.0 - conf.depth_margin), hi * (1.0 + conf.depth_margin)
    out[:, 0] = np.maximum(out[:, 0], 1e-6 * np.nan_to_num(out[:, 1], nan=1.0))
    return out


# ----------------------------------------------------------------------------------------- pycolmap
def reconstruction_arrays(rec) -> dict[str, np.ndarray | list]:
    """Pull what selection needs out of a pycolmap Reconstruction, views in sorted image-name order.

    Returns image_ids [N], names [N], Ks [N,3,3], extrinsics [N,4,4], sizes [N,2], centers [N,3],
    points [P,3], point_index [M], view_index [M].
    """
    ids = sorted(rec.reg_image_ids(), key=lambda i: rec.image(i).name)
    pos = {iid: k for k, iid in enumerate(ids)}
    Ks, Es, sizes, centers = [], [], [], []
    for iid in ids:
        im = rec.image(iid)
        cam = rec.cameras[im.camera_id]
        E = np.eye(4)
        E[:3, :4] = im.cam_from_world().matrix()
        Ks.append(cam.calibration_matrix())
        Es.append(E)
        sizes.append((cam.width, cam.height))
        centers.append(-E[:3, :3].T @ E[:3, 3])
    pts, pidx, vidx = [], [], []
    for k, (_, pt) in enumerate(rec.points3D.items()):
        pts.append(pt.xyz)
        seen = {el.image_id for el in pt.track.elements if el.image_id in pos}
        for iid in seen:
            pidx.append(k)
            vidx.append(pos[iid])
    return {
        "image_ids": ids, "names": [rec.image(i).name for i in ids],
        "Ks": np.array(Ks).reshape(-1, 3, 3), "extrinsics": np.array(Es).reshape(-1, 4, 4),
        "sizes": np.array(sizes, dtype=np.int64).reshape(-1, 2), "centers": np.array(centers).reshape(-1, 3),
        "points": np.array(pts, dtype=np.float64).reshape(-1, 3),
        "point_index": np.array(pidx, dtype=np.int64), "view_index": np.array(vidx, dtype=np.int64),
    }


def frustum_points(Ks: np.ndarray, extrinsics: np.ndarray, sizes: np.ndarray, ranges: np.ndarray,
                   grid: int = 8, depths: int = 4) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pseudo sparse points for scenes that come without any (an MVSNet layout with no pair.txt).

    Samples a grid of pixels at a few depths inside each view's depth range and calls a sample
    "seen" by every view it projects into, in front of the camera and inside the depth range.
    Returns (points [P,3], point_index [M], view_index [M]) for :func:`pair_scores`.

    The depths are uniform in inverse depth, the prior the depth stage's sweep assumes (its
    hypotheses are uniform in 1/d). Uniform in depth, a generic range (a video's 0.25-10 m) puts
    three of four samples in its far half, where every baseline looks narrow and distant frames
    still "overlap": the score then picked a video's far frames (frame 0 got 19, 14, 15, 13 of 20),
    which share little of the near scene. In 1/d the near samples, where overlap falls off with
    baseline and rotation, weigh as much as a disparity step does in the sweep. A tight range (an
    object's bounding sphere) gives nearly the same samples either way.
    """
    pts = []
    for v in range(len(Ks)):
        w, h = sizes[v]
        xs, ys = np.meshgrid(np.linspace(0.1, 0.9, grid) * w, np.linspace(0.1, 0.9, grid) * h)
        rays = np.linalg.inv(Ks[v]) @ np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)])
        for d in 1.0 / np.linspace(1.0 / ranges[v, 0], 1.0 / ranges[v, 1], depths + 2)[1:-1]:
            cam = rays * d
            R, t = extrinsics[v, :3, :3], extrinsics[v, :3, 3]
            pts.append((R.T @ (cam - t[:, None])).T)
    points = np.concatenate(pts)
    pidx, vidx = [], []
    for v in range(len(Ks)):
        cam = points @ extrinsics[v, :3, :3].T + extrinsics[v, :3, 3]
        z = np.maximum(cam[:, 2], 1e-12)
        uv = (cam @ Ks[v].T)[:, :2] / z[:, None]
        w, h = sizes[v]
        ok = (cam[:, 2] > ranges[v, 0]) & (cam[:, 2] < ranges[v, 1]) & (uv[:, 0] >= 0) & (uv[:, 0] < w) \
            & (uv[:, 1] >= 0) & (uv[:, 1] < h)
        idx = np.flatnonzero(ok)
        pidx.append(idx)
        vidx.append(np.full(len(idx), v))
    return points, np.concatenate(pidx), np.concatenate(vidx)
