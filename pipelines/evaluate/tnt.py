"""Tanks and Temples: precision, recall and F-score at the scene's tau (reference/evaluation.md, section 3).

The official toolbox (python_toolbox/evaluation) maps the reconstruction into the GT frame, crops
both clouds with the scene's SelectionPolygonVolume, voxel-downsamples both to tau/2, and scores
precision = mean(d(rec -> GT) < tau), recall = mean(d(GT -> rec) < tau), F = 2PR / (P + R).
The cropping, down-sampling and distances use open3d, the library the toolbox itself uses, so
they agree with it.

Alignment (``tnt_frame``):
- "colmap" (default): the cloud is in the frame of the reference COLMAP-SfM cameras
  (<S>_COLMAP_SfM.log, which is what you get when you reconstruct from the provided cameras); the
  given <S>_trans.txt maps it to the GT. This is the official alignment whenever the trajectories agree.
- "gt": the cloud is already in the GT frame.
- a .log path: your own camera trajectory. Its centres are registered to trans x (reference centres)
  by a similarity with RANSAC over index-to-index correspondences (threshold 0.2, 6 points; the
  official parameters, open3d's current API). Simplified: no <S>_mapping_reference.txt support,
  so the two logs must have the same number of poses.
``tnt_icp`` adds the official three-stage ICP refinement (voxel tau / 80 tau, voxel tau/2 / 20 tau,
uniform / 2 tau; point-to-point with scaling; criteria relative_fitness 1e-6, relative_rmse 20,
max_iteration 30, reproducing the toolbox's positional-argument quirk).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .. import io, log
from ..errors import GomvsError

TAU = {"Barn": 0.01, "Caterpillar": 0.005, "Church": 0.025, "Courthouse": 0.025, "Ignatius": 0.003,
       "Meetingroom": 0.01, "Truck": 0.005}


def _o3d():
    import open3d as o3d

    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    return o3d


def _pcd(xyz: np.ndarray):
    o3d = _o3d()
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(xyz, np.float64)))


def read_log(path: Path) -> np.ndarray:
    """A .log trajectory: per camera a line of 3 ints then a 4x4 camera-to-world matrix. -> [N,4,4]"""
    try:
        rows = [line.split() for line in Path(path).read_text().splitlines() if line.strip()]
        if len(rows) % 5:
            raise ValueError(f"{len(rows)} non-empty lines is not a multiple of 5")
        return np.array([[[float(v) for v in r] for r in rows[i + 1:i + 5]] for i in range(0, len(rows), 5)])
    except (OSError, ValueError) as e:
        raise GomvsError(f"{path}: not a readable .log trajectory ({e})") from None


def scene_files(root: Path) -> dict[str, Path]:
    root = Path(root)
    s = root.name
    files = {"gt": root / f"{s}.ply", "crop": root / f"{s}.json", "trans": root / f"{s}_trans.txt",
             "log": root / f"{s}_COLMAP_SfM.log"}
    for key in ("gt", "crop", "trans"):
        if not files[key].is_file():
            raise GomvsError(f"Tanks and Temples ground truth missing: expected {files[key]} (the scene "
                             "folder is named after the scene, e.g. .../Ignatius/Ignatius.ply)")
    return files


def _crop(vol, xyz: np.ndarray) -> np.ndarray:
    return np.asarray(vol.crop_point_cloud(_pcd(xyz)).points)


def trajectory_transform(own_log: Path, ref_log: Path, trans: np.ndarray, seed: int = 0) -> np.ndarray:
    """Similarity mapping the submitted trajectory's frame to the GT frame (official RANSAC parameters)."""
    o3d = _o3d()
    reg = o3d.pipelines.registration
    own, ref = read_log(own_log), read_log(ref_log)
    if len(own) != len(ref):
        raise GomvsError(f"{own_log}: {len(own)} poses but the reference {ref_log.name} has {len(ref)}; the "
                         "trajectories must correspond index to index")
    src = _pcd(own[:, :3, 3])
    dst = _pcd(ref[:, :3, 3])
    dst.transform(trans)
    corr = o3d.utility.Vector2iVector(np.repeat(np.arange(len(own))[:, None], 2, 1))
    o3d.utility.random.seed(seed)
    r = reg.registration_ransac_based_on_correspondence(
        src, dst, corr, 0.2, reg.TransformationEstimationPointToPoint(True), 6, [],
        reg.RANSACConvergenceCriteria(100000, 0.999))
    return np.asarray(r.transformation)


def refine_icp(rec: np.ndarray, gt: np.ndarray, vol, init: np.ndarray, tau: float) -> np.ndarray:
    """The toolbox's registration_vol_ds x2 + registration_unif."""
    o3d = _o3d()
    reg = o3d.pipelines.registration
    crit = reg.ICPConvergenceCriteria(1e-6, 20)  # = relative_fitness 1e-6, relative_rmse 20, max_iteration 30

    def prep(xyz, T, voxel):
        p = _pcd(xyz)
        p.transform(T)
        p = vol.crop_point_cloud(p)
        if voxel is not None:
            return p.voxel_down_sample(voxel)
        n = len(p.points)
        return p.uniform_down_sample(int(round(n / 4e6))) if n > 4e6 else p

    T = init
    for voxel, thr in ((tau, 80 * tau), (tau / 2, 20 * tau), (None, 2 * tau)):
        r = reg.registration_icp(prep(rec, T, voxel), prep(gt, np.eye(4), voxel), thr, np.eye(4),
                                 reg.TransformationEstimationPointToPoint(True), crit)
        T = np.asarray(r.transformation) @ T
    return T


def score(rec: np.ndarray, gt: np.ndarray, vol, T: np.ndarray, tau: float) -> dict:
    """EvaluateHisto: transform + crop + voxel tau/2 both, distances both ways, P/R/F at tau."""
    s = _pcd(rec)
    s.transform(T)
    s = vol.crop_point_cloud(s).voxel_down_sample(tau / 2)
    t = vol.crop_point_cloud(_pcd(gt)).voxel_down_sample(tau / 2)
    d1 = np.asarray(s.compute_point_cloud_distance(t)) if len(s.points) and len(t.points) else np.zeros(0)
    d2 = np.asarray(t.compute_point_cloud_distance(s)) if len(s.points) and len(t.points) else np.zeros(0)
    if len(d1) == 0 or len(d2) == 0:
        p = r = f = 0.0
    else:
        p, r = float((d1 < tau).mean()), float((d2 < tau).mean())
        f = 2 * p * r / (p + r) if p + r > 0 else 0.0
    return {"precision": p, "recall": r, "fscore": f, "d1": d1, "d2": d2,
            "source": np.asarray(s.points), "target": np.asarray(t.points)}


def hot_r(x: np.ndarray) -> np.ndarray:
    """matplotlib's 'hot_r' colormap (256 levels) for x in [0, 1] -> uint8 RGB."""
    v = 1 - np.floor(np.clip(x, 0, 1) * 255.999) / 255
    r = np.interp(v, [0, 0.365079, 1], [0.0416, 1, 1])
    g = np.interp(v, [0, 0.365079, 0.746032, 1], [0, 0, 1, 1])
    b = np.interp(v, [0, 0.746032, 1], [0, 0, 1])
    return np.round(np.stack([r, g, b], 1) * 255).astype(np.uint8)


def evaluate_file(cloud: Path, conf) -> dict:
    timer = log.Timer()
    files = scene_files(conf.tnt)
    name = Path(conf.tnt).name
    tau = conf.tnt_tau or TAU.get(name)
    if tau is None:
        raise GomvsError(f"{conf.tnt}: scene '{name}' has no known tau ({', '.join(TAU)}); give --tau")
    try:
        trans = np.loadtxt(files["trans"]).reshape(4, 4)
    except ValueError as e:
        raise GomvsError(f"{files['trans']}: expected a 4x4 matrix ({e})") from None
    o3d = _o3d()
    vol = o3d.visualization.read_selection_polygon_volume(str(files["crop"]))
    if len(np.asarray(vol.bounding_polygon)) < 3:
        raise GomvsError(f"{files['crop']}: not a SelectionPolygonVolume with a bounding polygon")
    rec = io.read_ply(cloud)["xyz"]
    rec = rec[np.isfinite(rec).all(1)]
    if len(rec) == 0:
        raise GomvsError(f"{cloud}: the cloud has no points with finite coordinates; nothing to score "
                         "(did fusion keep any points?)")
    gt = io.read_ply(files["gt"])["xyz"]
    frame = conf.tnt_frame
    if frame == "colmap":
        T = trans
    elif frame == "gt":
        T = np.eye(4)
    else:
        if not Path(frame).is_file() or not files["log"].is_file():
            raise GomvsError(f"--tnt-frame {frame}: give 'colmap', 'gt' or an existing .log trajectory (and "
                             f"the scene needs {files['log']})")
        T = trajectory_transform(Path(frame), files["log"], trans, seed=conf.seed or 0)
    if conf.tnt_icp:
        T = refine_icp(rec, gt, vol, T, tau)
    s = score(rec, gt, vol, T, tau)
    notes = []
    if len(s["source"]) == 0:
        notes.append("no reconstruction point falls inside the crop volume after alignment: wrong frame "
                     "or units? (try --tnt-frame gt, or a trajectory .log)")
        log.warn(notes[-1])
    bins = np.arange(0, 5 * tau, tau / 100)
    curve = {}
    for key, d in (("precision", s["d1"]), ("recall", s["d2"])):
        curve[key] = (np.searchsorted(np.sort(d), bins, side="right") / max(len(d), 1)).tolist()
    fcurve = [2 * p * r / (p + r) if p + r > 0 else 0.0 for p, r in zip(curve["precision"], curve["recall"])]
    scores = {"tau": tau, "precision": s["precision"], "recall": s["recall"], "fscore": s["fscore"],
              "n_source": int(len(s["source"])), "n_target": int(len(s["target"])), "transform": T.tolist()}
    plots = [{"file": f"PR_{name}_@d_th_0_{int(round(tau * 1e4)):04d}.png",
              "title": f"{name}: precision and recall",
              "xlabel": "distance (m)", "ylabel": "fraction", "x": bins.tolist(),
              "series": {"precision": curve["precision"], "recall": curve["recall"], "F-score": fcurve},
              "vlines": [{"x": tau, "label": f"tau = {tau:g}"}]}]
    vis = [{"file": f"{name}.precision.ply", "xyz": s["source"], "rgb": hot_r(s["d1"] / (3 * tau))},
           {"file": f"{name}.recall.ply", "xyz": s["target"], "rgb": hot_r(s["d2"] / (3 * tau))}]
    return {"benchmark": "tnt", "name": name, "source": str(cloud), "scores": scores, "plots": plots,
            "vis": vis,
            "notes": notes, "seconds": timer.elapsed,
            "options": {"frame": frame, "icp": conf.tnt_icp, "tau": tau}}
