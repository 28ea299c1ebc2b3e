"""`gomvs sfm IMAGES -w WS`: photos -> cameras, view pairs and depth ranges (MVSNet layout)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import click

from pipelines.cameras.sfm import SfmConf
from pipelines.cameras.view_selection import SelectionConf
from pipelines.errors import GomvsError

from .common import force_option, open_workspace, verify_option, workspace_option

_D = SfmConf()


def parse_intrinsics(spec: str | None) -> tuple[float, float, float, float] | None:
    if not spec:
        return None
    try:
        vals = tuple(float(v) for v in spec.replace(" ", ",").split(",") if v)
    except ValueError:
        vals = ()
    if len(vals) != 4 or vals[0] <= 0 or vals[1] <= 0:
        raise GomvsError(f"--intrinsics '{spec}': expected four numbers fx,fy,cx,cy (pixels, at the photos' size)")
    return vals  # type: ignore[return-value]


@click.command("sfm")
@click.argument("images", type=click.Path(path_type=Path))
@workspace_option
@force_option
@verify_option
@click.option("--matcher", type=click.Choice(["auto", "exhaustive", "sequential", "retrieval"]), default=_D.matcher,
              show_default=True, help="Which image pairs to match: auto = exhaustive up to --exhaustive-max images, "
              "retrieval (visual-word similarity + file-order neighbours) above; sequential for video frames.")
@click.option("--overlap", type=int, default=_D.overlap, show_default=True,
              help="--matcher sequential: each frame is matched with the N frames 1, 2, 4, ... 2^(N-1) after it "
              "in file-name order (COLMAP's quadratic overlap); retrieval: with the N next ones.")
@click.option("--exhaustive-max", type=int, default=_D.exhaustive_max, show_default=True,
              help="Largest image count that --matcher auto matches exhaustively.")
@click.option("--mapper", type=click.Choice(["incremental", "global"]), default=_D.mapper, show_default=True,
              help="Incremental (COLMAP) or global (GLOMAP) mapping.")
@click.option("--camera-model", default=_D.camera_model, show_default=True,
              help="COLMAP camera model when intrinsics are unknown (SIMPLE_RADIAL, OPENCV, ...).")
@click.option("--camera-mode", type=click.Choice(["auto", "single", "per-image"]), default=_D.camera_mode,
              show_default=True, help="One shared camera or one per photo; auto shares when all sizes agree.")
@click.option("--intrinsics", default=None, metavar="FX,FY,CX,CY",
              help="Known intrinsics in pixels at the photos' size: a fixed PINHOLE camera for all photos.")
@click.option("--refine-intrinsics", is_flag=True,
              help="With --intrinsics: take the camera as a start and refine its focal length (fx, fy) to the "
              "images (fx, fy scaled together when the pixels are square), principal point held; given and refined "
              "camera in WS/sfm/manifest.json.")
@click.option("--refine-principal-point", is_flag=True,
              help="With --refine-intrinsics: refine the principal point too (images rarely constrain it).")
@click.option("--max-features", type=int, default=_D.max_features, show_default=True, help="SIFT features per image.")
@click.option("--peak-threshold", type=float, default=_D.peak_threshold, show_default=True,
              help="SIFT detection threshold (lower: more features on small or smooth images).")
@click.option("--max-size", type=int, default=_D.max_size, show_default=True,
              help="Longest side of the workspace images after undistortion (-1 keeps the photos' size).")
@click.option("--num-src", type=int, default=SelectionConf().num_src, show_default=True,
              help="Source views kept per view in pair.txt.")
@click.option("--depth-margin", type=float, default=SelectionConf().depth_margin, show_default=True,
              help="Relative widening of each view's depth range beyond its sparse points' 1st-99th percentiles.")
@click.option("--seed", type=int, default=_D.seed, show_default=True, help="Random seed (COLMAP RANSAC, mapping).")
@click.option("--threads", type=int, default=_D.num_threads, show_default=True,
              help="COLMAP threads (-1: all cores); does not change the cache key.")
@click.option("--repeatable/--no-repeatable", default=_D.repeatable, show_default=True,
              help="The same cameras at any --threads: image ids in name order, RANSAC seeded per pair, mapping "
              "on one thread up to 40 photos; --no-repeatable: COLMAP's thread-timing-dependent order.")
def command(images: Path, workspace: Path, force: bool, matcher: str, overlap: int, exhaustive_max: int, mapper: str,
            camera_model: str, camera_mode: str, intrinsics: str | None, refine_intrinsics: bool,
            refine_principal_point: bool, max_features: int, peak_threshold: float, max_size: int,
            num_src: int, depth_margin: float, seed: int, threads: int, repeatable: bool) -> None:
    """Structure from motion on the photos in IMAGES (pycolmap, CPU).

    Writes WS/images (undistorted, renamed XXXXXXXX.jpg|png), WS/cams, WS/pair.txt and WS/sfm
    (database, sparse models, COLMAP's log, names.json). A rerun with the same photos and options
    is a cache hit; a changed option reruns only the steps it affects.
    """
    from pipelines.cameras import sfm

    if num_src < 1:
        raise GomvsError(f"--num-src {num_src}: need at least 1 source view")
    sel = replace(SelectionConf(), num_src=num_src, depth_margin=depth_margin)
    if overlap < 1:
        raise GomvsError(f"--overlap {overlap}: need at least 1 neighbour")
    if refine_principal_point and not refine_intrinsics:
        raise GomvsError("--refine-principal-point goes with --refine-intrinsics (the focal length is refined too)")
    refine = "none" if not refine_intrinsics else "focal+principal-point" if refine_principal_point else "focal"
    conf = replace(_D, refine_intrinsics=refine, images=images, matcher=matcher, overlap=overlap, exhaustive_max=exhaustive_max, mapper=mapper, camera_model=camera_model,
                   camera_mode=camera_mode, intrinsics=parse_intrinsics(intrinsics), max_features=max_features, peak_threshold=peak_threshold,
                   max_size=max_size, seed=seed, selection=sel, num_threads=threads, repeatable=repeatable)
    sfm.run(open_workspace(workspace), conf, force=force)
