"""`gomvs reconstruct IMAGES -w WS`: the whole chain, reusing whatever is cached."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import click

from .common import (
    force_option,
    method_option,
    open_workspace,
    parallel_conf,
    parallel_options,
    parse_method_options,
    verify_option,
    workspace_option,
)
from .depth import _size
from .sfm import parse_intrinsics


@click.command("reconstruct")
@click.argument("images", type=click.Path(path_type=Path))
@workspace_option
@click.option("--weights", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="GoMVS checkpoint for the depth stage; without it the training-free method runs.")
@click.option("--normal-weights", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Omnidata normal checkpoint (omnidata_dpt_normal_v2.ckpt); without it normals come from "
                   "the coarse depth.")
@click.option("--intrinsics", default=None, metavar="FX,FY,CX,CY",
              help="Known intrinsics in pixels at the photos' size (else EXIF or self-calibration).")
@click.option("--refine-intrinsics", is_flag=True,
              help="With --intrinsics: a start, its focal length refined to the images (see `gomvs sfm "
                   "--help`).")
@click.option("--refine-poses", is_flag=True,
              help="IMAGES with cameras (cams/): bundle-adjust them on import (see `gomvs import --help`).")
@click.option("--matcher", type=click.Choice(["auto", "exhaustive", "sequential", "retrieval"]),
              default="auto",
              show_default=True, help="SfM image pairs: exhaustive for small sets, retrieval for large ones.")
@click.option("--max-size", default="1152x864", show_default=True,
              help="Largest WxH the depth stage works at; bigger images are downscaled keeping their aspect.")
@click.option("--num-views", type=int, default=None,
              help="Views per depth estimate: the reference plus N-1 sources (default: 5 for the network; "
                   "for the training-free method 1 + its `sources` option, of which pass 1 sweeps the "
                   "best few).")
@click.option("--precision", type=click.Choice(["fp32", "bf16", "fp16"]), default="fp32", show_default=True,
              help="Depth network precision (bf16 is several times faster on AMX CPUs).")
@click.option("--device", default="auto", show_default=True, help="auto (CUDA when present), cpu or cuda.")
@click.option("--fuse-preset", type=click.Choice(["default", "dtu", "tnt", "eth3d"]), default="default",
              show_default=True, help="Fusion thresholds (see `gomvs fuse --help`).")
@click.option("--mesh", "with_mesh", is_flag=True,
              help="End with the mesh stage: WS/mesh.ply (see `gomvs mesh`).")
@click.option("--simplify", type=int, default=None, metavar="N", help="With --mesh: at most N triangles.")
@method_option
@parallel_options
@force_option
@verify_option
def command(images, workspace, weights, normal_weights, intrinsics, refine_intrinsics, refine_poses, matcher,
            max_size, num_views, precision, device,
            fuse_preset, with_mesh, simplify, method_options, workers, threads, ray_address, force) -> None:
    """Photos in IMAGES -> WS/fused.ply: sfm, normals, depth, fuse (and mesh with --mesh).

    Every stage caches its results in WS; a rerun with changed options redoes only the stages
    they affect (and the ones after them). Run single stages (gomvs sfm/normals/depth/fuse) for
    all of their options.
    """
    from pipelines import depth, fusion, reconstruct
    from pipelines.cameras import sfm
    from pipelines.mesh import MeshConf
    from pipelines.normals.stage import NormalsConf

    par = parallel_conf(workers, threads, ray_address)  # normals and depth fan out the same way
    conf = reconstruct.ReconstructConf(
        sfm=replace(sfm.SfmConf(), intrinsics=parse_intrinsics(intrinsics), matcher=matcher,
                    refine_intrinsics="focal" if refine_intrinsics else "none"),
        normals=NormalsConf(source="mono" if normal_weights else "auto", weights=normal_weights,
                            parallel=par),
        depth=depth.DepthConf(weights=str(weights) if weights else None, num_views=num_views,
                              max_size=_size(max_size), precision=precision, device=device,
                              method_options=parse_method_options(method_options), parallel=par),
        fuse=fusion.make_conf(fuse_preset, device="cuda" if device.startswith("cuda") else "auto"),
        mesh=MeshConf(simplify=simplify) if with_mesh or simplify else None,
        refine_poses=refine_poses,
    )
    reconstruct.run(open_workspace(workspace), images, conf, force=force)
