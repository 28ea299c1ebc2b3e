"""`gomvs eval`: benchmark scores (DTU, ETH3D, Tanks and Temples) and depth-map metrics."""

from __future__ import annotations

from pathlib import Path

import click

from pipelines.errors import GomvsError

from .common import remember_workspace

_path = click.Path(path_type=Path)
_dir = click.Path(file_okay=False, path_type=Path)


def _floats(spec: str | None, what: str) -> tuple[float, ...]:
    if not spec:
        return ()
    try:
        vals = tuple(float(x) for x in spec.split(",") if x.strip())
    except ValueError:
        raise GomvsError(f"{what} '{spec}': expected numbers separated by commas, "
                         "e.g. 0.01,0.02,0.05") from None
    if any(v <= 0 for v in vals):
        raise GomvsError(f"{what} '{spec}': every value must be positive")
    return vals


@click.command("eval")
@click.argument("inputs", nargs=-1, type=_path)
@click.option("--dtu", type=_dir, help="DTU root holding ObsMask/ObsMask{N}_10.mat, ObsMask/Plane{N}.mat and "
              "Points/stl/stl{NNN}_total.ply.")
@click.option("--scan", "scan",
              help="DTU scan(s): 24, 1,4,9-12, 'test' (22-scan split) or 'all'. Several scans "
              "take one cloud each, or one pattern like 'out/mvsnet{scan:03d}_l3.ply'.")
@click.option("--mode", type=click.Choice(["auto", "points", "mesh"]), default="auto", show_default=True,
              help="DTU: points = vertices only; mesh = up-sample the triangles (official "
              "MeshSupSamp); auto = mesh when the PLY has faces.")
@click.option("--seed", type=int, default=0, show_default=True,
              help="Seed of DTU's random 0.2 mm reduction order (results vary ~1e-4 relative between seeds).")
@click.option("--unseeded", is_flag=True,
              help="DTU: a fresh random reduction order each run, like the official code.")
@click.option("--eth3d", type=_path,
              help="ETH3D scene root (with dslr_scan_eval/scan_alignment.mlp) or the .mlp.")
@click.option("--tolerances", default="0.01,0.02,0.05,0.1,0.2,0.5", show_default=True,
              help="ETH3D tolerances in metres.")
@click.option("--voxel-size", type=float, default=0.01, show_default=True,
              help="ETH3D averaging cell size (m).")
@click.option("--tnt", type=_dir,
              help="Tanks and Temples scene folder (<S>.ply, <S>.json crop, <S>_trans.txt).")
@click.option("--tnt-frame", default="colmap", show_default=True,
              help="T&T: 'colmap' = the cloud is in the reference COLMAP-SfM frame (apply <S>_trans.txt); "
              "'gt' = already aligned; or a trajectory .log of your cameras to register against the "
              "reference.")
@click.option("--tnt-icp", is_flag=True, help="T&T: refine the alignment with the official 3-stage ICP.")
@click.option("--tau", type=float, help="T&T: override the scene's distance threshold (m).")
@click.option("--gt-depth", type=_dir,
              help="Depth metrics: folder of GT depth XXXXXXXX.pfm (e.g. SCENE/gt/depth); "
              "the input is a workspace with depth/.")
@click.option("--depth-rel", default="0.01,0.02,0.05,0.1", show_default=True,
              help="Depth metrics: relative-error thresholds |d-g|/g for the 'fraction within' columns.")
@click.option("--depth-abs", default="",
              help="Depth metrics: absolute-error thresholds in scene units, e.g. 2,4,8.")
@click.option("-o", "--out", type=_dir, help="Report folder (default: <cloud dir>/<cloud stem>_eval).")
@click.option("--no-clouds", is_flag=True, help="Do not write the error-coloured PLYs.")
@click.option("--no-plots", is_flag=True, help="Do not draw the PNG plots.")
def command(inputs, dtu, scan, mode, seed, unseeded, eth3d, tolerances, voxel_size, tnt, tnt_frame, tnt_icp,
            tau, gt_depth, depth_rel, depth_abs, out, no_clouds, no_plots) -> None:
    """Score a reconstruction against a benchmark's ground truth.

    \b
    gomvs eval fused.ply --dtu DTU/ --scan 24
    gomvs eval 'out/mvsnet{scan:03d}_l3.ply' --dtu DTU/ --scan test
    gomvs eval fused.ply --eth3d eth3d/courtyard
    gomvs eval fused.ply --tnt tnt/Ignatius
    gomvs eval WS --gt-depth SCENE/gt/depth

    Writes report.json, report.md, PNG plots and error-coloured clouds to the report folder.
    """
    from pipelines import evaluate

    scans = None
    if scan:  # (the DTU module loads scipy's I/O and KD-trees: 0.3-1 s that --eth3d does not need)
        from pipelines.evaluate.dtu import parse_scans

        scans = parse_scans(scan)
    tols = _floats(tolerances, "--tolerances")
    if eth3d is not None and not tols:
        raise GomvsError("--tolerances: give at least one tolerance")
    conf = evaluate.EvalConfig(
        inputs=list(inputs), dtu=dtu, scans=scans, eth3d=eth3d,
        tolerances=tuple(sorted(tols)), voxel_size=voxel_size, tnt=tnt, tnt_frame=tnt_frame, tnt_icp=tnt_icp,
        tnt_tau=tau, gt_depth=gt_depth, depth_rel=_floats(depth_rel, "--depth-rel"),
        depth_abs=_floats(depth_abs, "--depth-abs"), mode=mode, seed=None if unseeded else seed, out=out,
        clouds=not no_clouds, plots=not no_plots)
    evaluate.run(conf)
    if inputs and "{" not in str(inputs[0]):  # scoring WS/fused.ply (or WS): refresh WS/report.html with it
        remember_workspace(inputs[0] if Path(inputs[0]).is_dir() else Path(inputs[0]).parent)
