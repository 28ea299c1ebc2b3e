"""DTU MVS 2014: the official MATLAB protocol (PointCompareMain + ComputeStat_web), vectorised.

Units are mm in DTU world coordinates. Steps (reference/evaluation.md, section 1.1):
1. reducePts_haa: greedy 0.2 mm thinning in a (seeded) random order  -> :func:`points.reduce_points`
2. MaxDistCP, both directions: exact nearest-neighbour distance for "from" points inside the 60 mm
   block grid [BB0, BB0 + (floor((BB1-BB0)/60)+1)*60), 60 elsewhere or when no point is within 60.
3. DataInMask: Qv = round((p - BB0)/Res + 1) (MATLAB round: half away from zero, 1-based),
   1 <= Qv <= size(ObsMask) and ObsMask(Qv) != 0.  StlAbovePlane: P' [s; 1] > 0.
4. Accuracy = mean of data->stl distances of DataInMask points below 20 mm; completeness = mean of
   stl->data distances of StlAbovePlane points below 20 mm (>= 20 is dropped, not clipped);
   overall = (acc + comp) / 2 (the MVSNet convention).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from .. import io, log
from ..errors import GomvsError
from .points import reduce_points, spatial_order

MAX_DIST_CP = 60.0  # MaxDistCP's block size and distance cap (mm)
MAX_DIST = 20.0     # ComputeStat_web's outlier threshold (mm)
VIS_THRESHOLD = 10.0  # DTUeval-python's colour scale: white -> red over 0..10 mm

# learning-MVS test split (MVSNet and successors) and the full official list (GetUsedSets)
TEST_SCANS = [1, 4, 9, 10, 11, 12, 13, 15, 23, 24, 29, 32, 33, 34, 48, 49, 62, 75, 77, 110, 114, 118]
ALL_SCANS = [*range(1, 7), *range(9, 20), *range(21, 26), *range(28, 52), 55, *range(59, 66), 69, 74, 75,
             76, 77, 83, 84, *range(93, 101), 102, 103, 105, 106, 110, 114, 118, 122, 126, 127, 128]


@dataclass
class DTUGroundTruth:
    """One scan's official ground truth."""

    scan: int
    stl: np.ndarray      # [S,3] float64 structured-light points (mm)
    obs_mask: np.ndarray  # [nx,ny,nz] bool, voxel (i,j,k) (1-based) at BB0 + ([i j k]-1)*Res
    bb: np.ndarray       # [2,3] float64 [[xmin ymin zmin], [xmax ymax zmax]]
    res: float           # voxel size (mm)
    plane: np.ndarray    # [4] float64, "above" iff P[:3].p + P[3] > 0
    _tree: cKDTree | None = None

    @property
    def stl_tree(self) -> cKDTree:
        if self._tree is None:
            self._tree = cKDTree(self.stl)
        return self._tree


def gt_paths(root: Path, scan: int) -> dict[str, Path]:
    root = Path(root)
    return {"mask": root / "ObsMask" / f"ObsMask{scan}_10.mat",
            "plane": root / "ObsMask" / f"Plane{scan}.mat",
            "stl": root / "Points" / "stl" / f"stl{scan:03d}_total.ply"}


def _loadmat(path: Path, names: tuple[str, ...]) -> dict:
    import scipy.io

    if not path.is_file():
        raise GomvsError(f"DTU ground truth missing: expected {path} (the official ObsMask/ folder of the "
                         "DTU 'SampleSet/MVS Data' download)")
    try:
        mat = scipy.io.loadmat(str(path))
    except NotImplementedError:
        raise GomvsError(f"{path}: a MATLAB v7.3 (HDF5) file; re-save it as v5 (save(..., '-v7')) so "
                         "it can be read") from None
    except Exception as e:
        raise GomvsError(f"{path}: not a readable MATLAB .mat file ({e})") from None
    for n in names:
        if n not in mat:
            raise GomvsError(f"{path}: variable '{n}' is missing (found "
                             f"{sorted(k for k in mat if k[0] != '_')})")
    return mat


def load_gt(root: Path, scan: int) -> DTUGroundTruth:
    """Read ObsMask{scan}_10.mat (ObsMask, BB, Res), Plane{scan}.mat (P) and stl{scan:03d}_total.ply."""
    paths = gt_paths(root, scan)
    m = _loadmat(paths["mask"], ("ObsMask", "BB", "Res"))
    p = _loadmat(paths["plane"], ("P",))
    if not paths["stl"].is_file():
        raise GomvsError(f"DTU ground truth missing: expected {paths['stl']} (Points/stl/ of the DTU "
                         "download)")
    bb = np.asarray(m["BB"], np.float64)
    mask = np.asarray(m["ObsMask"]).astype(bool)
    if bb.shape != (2, 3) or mask.ndim != 3:
        raise GomvsError(f"{paths['mask']}: expected BB 2x3 and a 3-D ObsMask, got {bb.shape} and "
                         f"{mask.shape}")
    plane = np.asarray(p["P"], np.float64).ravel()
    if plane.size != 4:
        raise GomvsError(f"{paths['plane']}: P should hold 4 numbers, it holds {plane.size}")
    stl = io.read_ply(paths["stl"])["xyz"]
    stl = stl[spatial_order(stl, 1.0)]  # coherent KD-tree queries; the order carries no meaning
    return DTUGroundTruth(scan, stl, mask, bb, float(np.asarray(m["Res"]).ravel()[0]), plane)


# --------------------------------------------------------------------------------------- protocol
def matlab_round(v: np.ndarray) -> np.ndarray:
    """MATLAB round(): half away from zero (numpy's around rounds half to even). Exact in floats."""
    t = np.trunc(v)
    return t + np.sign(v) * (np.abs(v - t) >= 0.5)


def in_obs_mask(points: np.ndarray, mask: np.ndarray, bb: np.ndarray, res: float) -> np.ndarray:
    """DataInMask of PointCompareMain: 1-based voxel index, in range on every axis, mask set."""
    q = matlab_round((points - bb[0]) / res + 1).astype(np.int64)
    inside = np.all((q >= 1) & (q <= np.array(mask.shape)), axis=1)
    out = np.zeros(len(points), bool)
    qi = q[inside] - 1
    out[inside] = mask[qi[:, 0], qi[:, 1], qi[:, 2]]
    return out


def above_plane(points: np.ndarray, plane: np.ndarray) -> np.ndarray:
    return points @ plane[:3] + plane[3] > 0


def max_dist_cp(to_tree: cKDTree, from_pts: np.ndarray, bb: np.ndarray,
                max_dist: float = MAX_DIST_CP) -> np.ndarray:
    """MaxDistCP: nearest distance to the "to" points, exact below ``max_dist``, else ``max_dist``.

    Points outside the block grid [BB0, BB0 + (floor((BB1-BB0)/max_dist)+1)*max_dist) keep max_dist.
    The official per-block search looks one block further each way, so for a true distance below
    max_dist it finds the exact nearest neighbour; one global KD-tree query gives the same numbers.
    """
    dist = np.full(len(from_pts), max_dist)
    hi = bb[0] + (np.floor((bb[1] - bb[0]) / max_dist) + 1) * max_dist
    grid = np.all((from_pts >= bb[0]) & (from_pts < hi), axis=1)
    if grid.any() and to_tree.n:
        d, _ = to_tree.query(from_pts[grid], k=1, distance_upper_bound=max_dist, workers=-1)
        dist[grid] = np.minimum(d, max_dist)
    return dist


def _frame_hint(points: np.ndarray, gt: DTUGroundTruth) -> str:
    lo, hi = points.min(0), points.max(0)
    return (f"cloud box {np.round(lo, 3).tolist()}..{np.round(hi, 3).tolist()} vs mask box "
            f"{np.round(gt.bb[0], 1).tolist()}..{np.round(gt.bb[1], 1).tolist()} mm: is it this scan, in "
            "DTU world coordinates and in mm? (neural-surface outputs need their scale_mat applied first)")


def _stats(d: np.ndarray) -> dict:
    return {"mean": float(d.mean()), "median": float(np.median(d)),
            "var": float(d.var(ddof=1)) if len(d) > 1 else 0.0, "n": int(len(d))}


def evaluate(points: np.ndarray, gt: DTUGroundTruth, *, dst: float = 0.2, seed: int | None = 0,
             reduce: bool = True, source: str = "cloud") -> dict:
    """Score one reconstruction [N,3] (mm) against one scan. Returns scores, curves and per-point data.

    ``seed`` fixes the random order of the 0.2 mm reduction (None: unseeded, like the official code).
    """
    timer = log.Timer()
    n_in = len(points)
    if reduce:
        points = points[reduce_points(points, dst, seed=seed)]
    points = points[spatial_order(points, 1.0)]  # coherent KD-tree queries, 2-3x faster than random order
    data_in_mask = in_obs_mask(points, gt.obs_mask, gt.bb, gt.res)
    stl_above = above_plane(gt.stl, gt.plane)
    if not data_in_mask.any():
        raise GomvsError(f"{source}: none of its {len(points)} points falls inside the DTU observation mask "
                         f"of scan {gt.scan}; {_frame_hint(points, gt)}")
    # data -> stl only for the masked points (the others never enter a statistic)
    d_data = np.full(len(points), np.nan)
    d_data[data_in_mask] = max_dist_cp(gt.stl_tree, points[data_in_mask], gt.bb)
    d_stl = np.full(len(gt.stl), np.nan)
    d_stl[stl_above] = max_dist_cp(cKDTree(points), gt.stl[stl_above], gt.bb)
    acc_s = d_data[data_in_mask]
    acc_s = acc_s[acc_s < MAX_DIST]
    comp_s = d_stl[stl_above]
    comp_s = comp_s[comp_s < MAX_DIST]
    if len(acc_s) == 0 or len(comp_s) == 0:
        raise GomvsError(f"{source}: no point lies within {MAX_DIST:g} mm of the scan {gt.scan} ground truth "
                         f"({int(data_in_mask.sum())} of {len(points)} inside the observation mask); "
                         f"{_frame_hint(points, gt)}")
    if data_in_mask.mean() < 0.01:
        log.warn(f"{source}: only {100 * data_in_mask.mean():.2f} % of the points fall inside the mask "
                 f"of scan {gt.scan}; check the frame and units (mm)")
    acc, comp = _stats(acc_s), _stats(comp_s)
    scores = {"accuracy": acc["mean"], "completeness": comp["mean"],
              "overall": (acc["mean"] + comp["mean"]) / 2,
              "accuracy_median": acc["median"], "completeness_median": comp["median"],
              "accuracy_var": acc["var"], "completeness_var": comp["var"],
              "n_points": int(n_in), "n_reduced": int(len(points)), "n_in_mask": int(data_in_mask.sum()),
              "n_accuracy": acc["n"], "n_stl_above": int(stl_above.sum()), "n_completeness": comp["n"]}
    grid = np.geomspace(0.01, MAX_DIST, 200)
    name = f"scan{gt.scan:03d}"
    plot = {"file": f"{name}_cumulative.png", "title": f"DTU scan {gt.scan}: cumulative distance",
            "xlabel": "distance (mm)", "ylabel": "fraction of points <= distance", "x": grid.tolist(),
            "logx": True,
            "series": {"accuracy (data to stl, in ObsMask)": _cumulative(d_data[data_in_mask], grid),
                       "completeness (stl to data, above plane)": _cumulative(d_stl[stl_above], grid)}}
    vis = [{"file": f"{name}_accuracy.ply", "xyz": points, "rgb": vis_colors(d_data, data_in_mask)},
           {"file": f"{name}_completeness.ply", "xyz": gt.stl, "rgb": vis_colors(d_stl, stl_above)}]
    return {"benchmark": "dtu", "name": name, "scan": gt.scan, "source": source, "scores": scores,
            "plots": [plot], "vis": vis, "seconds": timer.elapsed}


def _cumulative(d: np.ndarray, grid: np.ndarray) -> list[float]:
    """Fraction of the samples with distance <= x, for each x of ``grid`` (all samples in the denominator)."""
    d = np.sort(d)
    return (np.searchsorted(d, grid, side="right") / max(len(d), 1)).tolist()


def vis_colors(dist: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """DTUeval-python's colours: blue = not scored (outside mask / below plane), green = >= 20 mm,
    white -> red = error / 10 mm. Returns uint8 [N,3]."""
    rgb = np.tile(np.array([0.0, 0.0, 1.0]), (len(dist), 1))
    alpha = np.clip(np.nan_to_num(dist[valid]), None, VIS_THRESHOLD)[:, None] / VIS_THRESHOLD
    rgb[valid] = np.array([1.0, 0, 0]) * alpha + np.array([1.0, 1, 1]) * (1 - alpha)
    far = valid & (np.nan_to_num(dist) >= MAX_DIST)
    rgb[far] = [0.0, 1.0, 0.0]
    return np.round(rgb * 255).astype(np.uint8)


def parse_scans(spec: str) -> list[int]:
    """'24', '1,4,9', '1-6', 'test' (the 22-scan learning-MVS split) or 'all' (GetUsedSets)."""
    spec = spec.strip().lower()
    if spec == "test":
        return list(TEST_SCANS)
    if spec == "all":
        return list(ALL_SCANS)
    try:
        return io.parse_id_list(spec)
    except ValueError:
        raise GomvsError(f"--scan '{spec}': expected a scan number, a list like 1,4,9-12, "
                         "'test' or 'all'") from None
