"""Depth-map metrics against ground-truth depth (synthetic scenes, any dataset with GT depth).

Per view, estimate ``WS/depth/XXXXXXXX.pfm`` against ``GT/XXXXXXXX.pfm`` (z-depth, 0 = none). A GT
map of another size is resampled to the estimate's size with nearest-neighbour lookup at
(x * W_gt / W_est, y * H_gt / H_est), the plain K scaling of DESIGN.md (no half-pixel shift), so depth
edges are never blended. Scored pixels have both depths > 0:
abs = |d - g|, rel = abs / g; mean / median / RMSE, fractions with rel < t (and abs < t when asked),
and coverage = scored pixels / GT pixels. The "all" numbers pool every pixel of every view.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .. import io, log
from ..errors import GomvsError


def _resample_nearest(g: np.ndarray, h: int, w: int) -> np.ndarray:
    if g.shape == (h, w):
        return g
    ys = np.minimum((np.arange(h) * g.shape[0] / h).astype(np.int64), g.shape[0] - 1)
    xs = np.minimum((np.arange(w) * g.shape[1] / w).astype(np.int64), g.shape[1] - 1)
    return g[ys[:, None], xs[None, :]]


def _metrics(abs_e: np.ndarray, rel_e: np.ndarray, n_gt: int, rel_t, abs_t) -> dict:
    n = len(abs_e)
    out = {"pixels": int(n), "gt_pixels": int(n_gt), "coverage": n / n_gt if n_gt else 0.0}
    if n == 0:
        out.update({"abs_mean": None, "abs_median": None, "rel_mean": None, "rmse": None})
        return out
    out.update({"abs_mean": float(abs_e.mean()), "abs_median": float(np.median(abs_e)),
                "rel_mean": float(rel_e.mean()), "rmse": float(np.sqrt((abs_e**2).mean()))})
    for t in rel_t:
        out[f"rel_within_{t:g}"] = float((rel_e < t).mean())
    for t in abs_t:
        out[f"within_{t:g}"] = float((abs_e < t).mean())
    return out


def evaluate_maps(pairs: list[tuple[int, Path, Path]], rel_t=(0.01, 0.02, 0.05, 0.1), abs_t=()) -> dict:
    """pairs: (view id, estimate PFM, GT PFM). Returns {"all": metrics, "views": [...], "abs", "rel"}."""
    views, all_abs, all_rel, n_gt = [], [], [], 0
    for v, est_path, gt_path in log.track(pairs, "depth metrics"):
        d = io.read_pfm(est_path).astype(np.float64)
        g = _resample_nearest(io.read_pfm(gt_path).astype(np.float64), *d.shape)
        gt_ok = np.isfinite(g) & (g > 0)
        ok = gt_ok & np.isfinite(d) & (d > 0)
        a = np.abs(d[ok] - g[ok])
        r = a / g[ok]
        m = _metrics(a, r, int(gt_ok.sum()), rel_t, abs_t)
        m["view"] = v
        views.append(m)
        all_abs.append(a)
        all_rel.append(r)
        n_gt += int(gt_ok.sum())
    a, r = np.concatenate(all_abs), np.concatenate(all_rel)
    res = _metrics(a, r, n_gt, rel_t, abs_t)
    res["views"] = len(views)
    return {"all": res, "views": views, "abs": a, "rel": r}


def _find_depth_dir(path: Path) -> Path:
    path = Path(path)
    if (path / "depth").is_dir():
        return path / "depth"
    if path.is_dir() and any(path.glob("*.pfm")):
        return path
    raise GomvsError(f"{path}: no depth/ folder with XXXXXXXX.pfm maps; give a workspace after `gomvs depth`")


def evaluate_workspace(ws: Path, conf) -> dict:
    timer = log.Timer()
    est_dir = _find_depth_dir(ws)
    gt_dir = Path(conf.gt_depth)
    if not gt_dir.is_dir():
        raise GomvsError(f"GT depth folder not found: {gt_dir} (synthetic scenes keep it in SCENE/gt/depth)")
    pairs, missing = [], []
    for p in sorted(est_dir.glob("*.pfm")):
        v = io.numeric_id(p.name)
        if v is None:
            continue
        g = gt_dir / f"{io.view_name(v)}.pfm"
        (pairs if g.is_file() else missing).append((v, p, g))
    if not pairs:
        expect = missing[0][2] if missing else gt_dir / "XXXXXXXX.pfm"
        raise GomvsError(f"no GT depth matches the estimates in {est_dir}: expected e.g. {expect}")
    if missing:
        log.warn(f"{len(missing)} views have no GT depth in {gt_dir} (e.g. {missing[0][2].name}); scored "
                 f"the other {len(pairs)}")
    res = evaluate_maps(pairs, conf.depth_rel, conf.depth_abs)
    s = res["all"]
    if s["pixels"] == 0:
        raise GomvsError(f"{est_dir}: no pixel has both an estimate and GT depth; are the maps of the "
                         "same views?")
    x_abs = np.linspace(0, 5 * max(s["abs_median"], 1e-12), 101)
    x_rel = np.linspace(0, 0.2, 101)

    def cum(e, x):
        return (np.searchsorted(np.sort(e), x, side="right") / len(e)).tolist()

    plots = [{"file": "depth_abs_cumulative.png", "title": "Depth: cumulative absolute error",
              "xlabel": "|d - g| (scene units)", "ylabel": "fraction of scored pixels", "x": x_abs.tolist(),
              "series": {"absolute error": cum(res["abs"], x_abs)}},
             {"file": "depth_rel_cumulative.png", "title": "Depth: cumulative relative error",
              "xlabel": "|d - g| / g",
              "ylabel": "fraction of scored pixels", "x": x_rel.tolist(),
              "series": {"relative error": cum(res["rel"], x_rel)}}]
    return {"benchmark": "gt_depth", "name": Path(ws).name or str(ws), "source": str(est_dir), "scores": s,
            "per_view": res["views"], "plots": plots, "vis": [], "seconds": timer.elapsed,
            "options": {"gt_depth": str(gt_dir), "rel_thresholds": list(conf.depth_rel),
                        "abs_thresholds": list(conf.depth_abs)}}
