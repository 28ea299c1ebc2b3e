"""`gomvs import SCENE -w WS`: a scene with cameras (MVSNet layout or COLMAP model) into the workspace."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import click

from pipelines.cameras.import_scene import ImportConf
from pipelines.cameras.view_selection import SelectionConf
from pipelines.errors import GomvsError

from .common import force_option, open_workspace, verify_option, workspace_option


@click.command("import")
@click.argument("scene", type=click.Path(path_type=Path))
@workspace_option
@force_option
@verify_option
@click.option("--max-size", type=int, default=ImportConf().max_size, show_default=True,
              help="COLMAP models: longest side of the undistorted workspace images (-1 keeps the size).")
@click.option("--num-src", type=int, default=SelectionConf().num_src, show_default=True,
              help="Source views per view when pairs are computed (COLMAP models, MVSNet scenes without pair.txt).")
@click.option("--recompute-pairs", is_flag=True,
              help="MVSNet layout: compute pair.txt from the cameras even when the scene ships one.")
@click.option("--threads", type=int, default=-1, show_default=True, help="Threads for undistortion (-1: all cores).")
@click.option("--allow-missing", is_flag=True,
              help="Depth maps missing for some views: import the others (fusion then uses those) instead of failing.")
@click.option("--no-depth", is_flag=True, help="Ignore depth maps found in SCENE; import the cameras only.")
@click.option("--refine-poses", is_flag=True,
              help="MVSNet layout: bundle-adjust the given poses against matches between the images (tracker poses "
                   "of a video or AR device), keeping the given units and frame; the given cams go to sfm/given_cams/.")
@click.option("--refine-intrinsics", is_flag=True, help="With --refine-poses: refine focal lengths and principal points too.")
@click.option("--rolling-shutter", "readout", default="0", metavar="READOUT|auto",
              help="MVSNet layout, video frames in view-id order: the sensor's top-to-bottom readout in frame steps "
                   "(0 = global shutter; auto: estimated from the frames' matches and poses). The workspace gets the "
                   "frames unsheared to their given poses (the turn read from the neighbouring frames); SCENE is only "
                   "read.")
def command(scene: Path, workspace: Path, force: bool, max_size: int, num_src: int, recompute_pairs: bool,
            threads: int, allow_missing: bool, no_depth: bool, refine_poses: bool, refine_intrinsics: bool,
            readout: str) -> None:
    """Import SCENE, a scene that already has cameras, into the workspace (same layout as `gomvs sfm`).

    \b
    SCENE is either
      - an MVSNet-layout scene (DTU, BlendedMVS, Tanks and Temples): images/ (or blended_images/),
        cams/XXXXXXXX_cam.txt and pair.txt (or cams/pair.txt); K is rescaled when it was made for
        another resolution than the images;
      - a COLMAP sparse model (cameras, images, points3D as .txt or .bin) with its images, e.g. an
        ETH3D scene; non-PINHOLE cameras are undistorted.

    \b
    Depth maps made by other tools are taken in as the depth stage, so `gomvs fuse` runs on them:
      - depth_est/XXXXXXXX.pfm (+ confidence/XXXXXXXX.pfm, confidence/XXXXXXXX_1|_2|_3.pfm) beside
        cams/, as the GoMVS / CasMVSNet / GeoMVSNet test scripts write them;
      - stereo/depth_maps/NAME.geometric.bin (or .photometric.bin) of a COLMAP dense workspace.
    Maps at another resolution than the images are fine (the cameras are scaled).
    """
    from pipelines.cameras import import_scene

    if readout != "auto":
        try:
            readout = float(readout)
        except ValueError:
            raise GomvsError(f"--rolling-shutter '{readout}': expected a readout in frame steps (e.g. 0.1) or 'auto'"
                             ) from None
    if num_src < 1:
        raise GomvsError(f"--num-src {num_src}: need at least 1 source view")
    conf = ImportConf(scene=scene, selection=replace(SelectionConf(), num_src=num_src), max_size=max_size,
                      recompute_pairs=recompute_pairs, num_threads=threads, depth=not no_depth,
                      allow_missing=allow_missing, refine_poses=refine_poses, refine_intrinsics=refine_intrinsics,
                      rolling_shutter=readout)
    import_scene.run(open_workspace(workspace), conf, force=force)
