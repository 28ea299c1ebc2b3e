"""`gomvs normals -w WS`: per-view surface normals (tiled monocular model, or from depth)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import click

from pipelines.normals.models import MODELS
from pipelines.normals.stage import NormalsConf

from .common import (
    force_option,
    open_workspace,
    parallel_conf,
    parallel_options,
    parse_views,
    verify_option,
    workspace_option,
)

_D = NormalsConf()


@click.command("normals")
@workspace_option
@force_option
@verify_option
@click.option("--from", "source", type=click.Choice(["auto", "mono", "depth", "coarse", "files"]),
              default=_D.source, show_default=True,
              help="mono: tiled monocular model (needs --weights); depth: closed form from the "
              "workspace's depth maps (--depth-dir); coarse: no maps, `gomvs depth` derives normals from its "
              "coarse stage; files: import maps from --normals-dir; auto: mono with --weights, else coarse.")
@click.option("--model", type=click.Choice(sorted(MODELS)), default=_D.model, show_default=True,
              help="Monocular normal model (pipelines/normals/models.py lists how to add one).")
@click.option("--weights", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Local checkpoint of the monocular model, e.g. omnidata_dpt_normal_v2.ckpt (never "
                   "downloaded).")
@click.option("--trust-checkpoint", is_flag=True,
              help="Allow full unpickling of a checkpoint that stores more than tensors (only for files "
                   "you trust).")
@click.option("--tile-size", type=int, default=_D.tile_size, show_default=True,
              help="Square tile size = model input, pixels of the working image (Omnidata: multiple of 32).")
@click.option("--overlap", type=int, default=_D.overlap, show_default=True,
              help="Minimum overlap of neighbouring tiles in pixels (tiles are aligned on it).")
@click.option("--batch-size", type=int, default=_D.batch_size, show_default=True,
              help="Tiles per forward pass.")
@click.option("--scale", type=float, default=_D.scale, show_default=True,
              help="Tile the image at this scale (more tiles = finer detail); output is at the image size.")
@click.option("--no-global-align", is_flag=True,
              help="Skip the final rotation of the tile mosaic onto a whole-image prediction.")
@click.option("--depth-dir", default=_D.depth_dir, show_default=True,
              help="For --from depth: workspace folder holding XXXXXXXX.pfm depth maps.")
@click.option("--max-depth-jump", type=float, default=None,
              help="For --from depth: leave out window neighbours whose depth differs from the centre's "
              "by more than this fraction (default: keep all, the official closed form; cleaner at "
              "occlusions, worse on grazing planes).")
@click.option("--normals-dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="For --from files: folder with XXXXXXXX.npy or the authors' NNNNNN_normal.npy maps.")
@click.option("--views", default=None, help="Only these view ids, e.g. 0,3,5-8 (default: all).")
@click.option("--device", default=_D.device, show_default=True, help="auto, cpu, cuda or cuda:N.")
@click.option("--precision", type=click.Choice(["fp32", "bf16", "fp16"]), default=_D.precision,
              show_default=True, help="Model arithmetic; bf16/fp16 are faster on GPUs that support them.")
@parallel_options
def command(workspace: Path, force: bool, source: str, model: str, weights: Path | None,
            trust_checkpoint: bool,
            tile_size: int, overlap: int, batch_size: int, scale: float, no_global_align: bool,
            depth_dir: str,
            max_depth_jump: float | None, normals_dir: Path | None, views: str | None, device: str,
            precision: str, workers: str, threads: int, ray_address: str | None) -> None:
    """Per-view surface normals into WS/normals (XXXXXXXX.npy in the GoMVS format + .png previews).

    Without --weights the default records that `gomvs depth` derives normals from its coarse stage.
    Finished views are kept if interrupted; a rerun with the same options is a cache hit.
    """
    from pipelines.normals import stage

    conf = replace(_D, source=source, model=model, weights=weights, trust_checkpoint=trust_checkpoint,
                   tile_size=tile_size, overlap=overlap, batch_size=batch_size, scale=scale,
                   align_global=not no_global_align, depth_dir=depth_dir,
                   max_depth_jump=max_depth_jump if max_depth_jump else None, normals_dir=normals_dir,
                   views=parse_views(views), device=device, precision=precision,
                   parallel=parallel_conf(workers, threads, ray_address))
    stage.run(open_workspace(workspace), conf, force=force)
