"""`gomvs eval`: benchmark scores for a cloud (DTU, ETH3D, Tanks and Temples) and depth-map metrics.

One entry point, :func:`run`, taking an :class:`EvalConfig`. Each benchmark module returns plain
result dicts ({"benchmark", "name", "scores", "curves", "vis"}); :mod:`.report` turns them into the
terminal table, report.json / report.md, PNG plots and error-coloured PLYs.
"""

from __future__ import annotations

import sys
from concurrent import futures
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from .. import log
from ..errors import GomvsError
from . import native, plots, report

ETH3D_TOLERANCES = (0.01, 0.02, 0.05, 0.1, 0.2, 0.5)


@dataclass
class EvalConfig:
    """What to score and how. Exactly one of dtu / eth3d / tnt / gt_depth is set.

    inputs:  clouds (.ply), workspace folders (their fused.ply; depth/ for depth metrics), or one
             pattern holding "{scan}" (e.g. "out/mvsnet{scan:03d}_l3.ply") for several DTU scans.
    dtu:     DTU root holding ObsMask/ and Points/stl/; scans: the scan numbers (one per input, or
             all through a pattern / a single workspace-free cloud for one scan).
    eth3d:   ETH3D scene root (or its dslr_scan_eval/scan_alignment.mlp); tolerances in metres,
             voxel_size (0.01), beam_start_radius (0.001125 m), beam_divergence_deg (0.011).
    tnt:     Tanks and Temples scene folder (<S>.ply, <S>.json, <S>_trans.txt, ...); tnt_frame:
             "colmap" (cloud in the reference COLMAP-SfM frame: apply <S>_trans.txt), "gt" (already
             aligned) or a trajectory .log path to register; tnt_icp: the official 3-stage ICP refinement.
    gt_depth: folder of GT depth PFMs (XXXXXXXX.pfm); depth_rel / depth_abs: thresholds for the
             "fraction within" metrics (relative |d-g|/g, absolute in scene units).
    mode:    "auto" | "points" | "mesh" (DTU: how faces are used; auto samples them when present).
    seed:    order of DTU's random 0.2 mm reduction (None: unseeded, as the official code); reduce:
             False skips it (not official; for debugging).
    out:     report folder (default <cloud dir>/<cloud stem>_eval/); clouds / plots: write the
             error-coloured PLYs / PNG plots.
    """

    inputs: list[Path]
    dtu: Path | None = None
    scans: list[int] | None = None
    eth3d: Path | None = None
    tolerances: tuple[float, ...] = ETH3D_TOLERANCES
    voxel_size: float = 0.01
    beam_start_radius: float = 0.001125
    beam_divergence_deg: float = 0.011
    tnt: Path | None = None
    tnt_frame: str = "colmap"
    tnt_icp: bool = False
    tnt_tau: float | None = None
    gt_depth: Path | None = None
    depth_rel: tuple[float, ...] = (0.01, 0.02, 0.05, 0.1)
    depth_abs: tuple[float, ...] = ()
    mode: str = "auto"
    seed: int | None = 0
    reduce: bool = True
    out: Path | None = None
    clouds: bool = True
    plots: bool = True


def _resolve_cloud(path: Path, fmt: dict | None = None) -> Path:
    text = str(path)
    if fmt and "{" in text:
        try:
            text = text.format(**fmt)
        except (KeyError, IndexError, ValueError) as e:
            raise GomvsError(f"{path}: bad pattern ({e}); use {{scan}} or {{scan:03d}}") from None
    p = Path(text)
    if p.is_dir():
        if (p / "fused.ply").is_file():
            return p / "fused.ply"
        raise GomvsError(f"{p}: a folder without fused.ply; give the cloud itself or run `gomvs fuse -w {p}`")
    if not p.is_file():
        raise GomvsError(f"{p}: reconstruction not found")
    return p


def _default_out(first: Path, tag: str) -> Path:
    first = Path(first)
    if first.is_dir():
        return first / ("eval_depth" if tag == "gt_depth" else f"eval_{tag}")
    return first.parent / f"{first.stem}_eval"


def run(conf: EvalConfig) -> dict:
    """Score, write the report folder, print the table; returns the report dict (as in report.json)."""
    chosen = [k for k in ("dtu", "eth3d", "tnt", "gt_depth") if getattr(conf, k) is not None]
    if len(chosen) != 1:
        raise GomvsError("choose one benchmark: --dtu DIR --scan N, --eth3d DIR, --tnt DIR or --gt-depth DIR")
    if not conf.inputs:
        raise GomvsError("give the reconstruction to score (a .ply, a workspace folder, or a {scan} pattern)")
    timer = log.Timer()
    kind = chosen[0]
    # the plots' helper process imports matplotlib while this one scores (plots.py says why); not
    # when this process has matplotlib already (a library caller that plots): drawing here is cheap
    plotter = plots.Plotter() if conf.plots and "matplotlib.pyplot" not in sys.modules else None
    try:
        return _run(conf, kind, timer, plotter)
    finally:
        if plotter is not None:
            plotter.close()
        native.release()  # the C kernels' kept work arrays (hundreds of MB at 2 M points)


def _run(conf: EvalConfig, kind: str, timer: log.Timer, plotter) -> dict:
    failed: list[OSError] = []  # the first write error; scoring goes on, the table is printed first

    def save_vis(res: dict, out: Path) -> None:
        if failed:
            res.pop("vis", None)
            return
        try:
            report.write_vis(res, out, conf.clouds)
        except OSError as e:
            res.pop("vis", None)
            failed.append(e)

    writing = None
    if kind == "dtu":
        results, out = _run_dtu(conf, save_vis)
    else:
        first = Path(conf.inputs[0]) if kind == "gt_depth" else _resolve_cloud(conf.inputs[0])
        out = Path(conf.out) if conf.out else _default_out(conf.inputs[0], kind)
        if kind == "eth3d":
            from . import eth3d

            res = eth3d.evaluate_file(first, conf)
        elif kind == "tnt":
            from . import tnt

            res = tnt.evaluate_file(first, conf)
        else:
            from . import depth_metrics

            res = depth_metrics.evaluate_workspace(first, conf)
        results = [res]
        if conf.clouds and res.get("vis"):
            # the coloured clouds (ETH3D: 12 files, 290 MB at 2 M points) are written while the table
            # prints and the plots draw: the writes wait on the disk, the plots on the interpreter
            res.setdefault("files", [])
            pool = ThreadPoolExecutor(1)
            writing = pool.submit(report.write_vis, res, out, True, res.pop("vis"))
            pool.shutdown(wait=False)
        else:
            save_vis(res, out)
    report.print_table(report.build(results, out, kind))
    if not failed:
        try:
            rep = report.write(results, out, kind, plots=conf.plots, wait=writing.result if writing else None,
                               plotter=plotter)
        except OSError as e:
            failed.append(e)
            if writing is not None:
                futures.wait([writing])  # the clouds are done (or failed) before the error is told
    if failed:
        e = failed[0]
        where = e.filename or out
        raise GomvsError(f"{where}: cannot write the report ({e.strerror or e}); the scores are printed "
                         "above but not saved; choose a writable report folder with -o DIR")
    log.summary("eval", f"{kind} scores for {len(results)} {'scene' if len(results) == 1 else 'scenes'}",
                timer.elapsed, str(out))
    return rep


def _run_dtu(conf: EvalConfig, save_vis) -> tuple[list[dict], Path]:
    from . import dtu
    from .points import load_cloud

    scans = conf.scans
    if not scans:
        raise GomvsError("--dtu needs --scan N (or a list: 1,4,9 / test / all)")
    pattern = len(conf.inputs) == 1 and "{" in str(conf.inputs[0])
    if pattern:
        pairs = [(s, _resolve_cloud(conf.inputs[0], {"scan": s})) for s in scans]
    elif len(conf.inputs) == len(scans):
        pairs = [(s, _resolve_cloud(p)) for s, p in zip(scans, conf.inputs)]
    else:
        raise GomvsError(f"{len(conf.inputs)} clouds for {len(scans)} scans; give one cloud per scan, or one "
                         "pattern with {scan} in it (e.g. 'out/mvsnet{scan:03d}_l3.ply')")
    if conf.out:
        out = Path(conf.out)
    elif len(pairs) > 1:
        out = pairs[0][1].parent / "dtu_eval"
    else:
        out = _default_out(conf.inputs[0], "dtu")
    results = []
    for scan, cloud in log.track(pairs, "DTU scans") if len(pairs) > 1 else pairs:
        gt = dtu.load_gt(conf.dtu, scan)
        pts, info = load_cloud(cloud, conf.mode)
        res = dtu.evaluate(pts, gt, seed=conf.seed, reduce=conf.reduce, source=str(cloud))
        res["input"] = info
        res["options"] = {"seed": conf.seed, "reduce": conf.reduce, "mode": conf.mode}
        save_vis(res, out)  # now, so memory does not grow with the number of scans
        results.append(res)
    return results, out
