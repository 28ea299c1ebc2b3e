"""`gomvs mesh`: a trimmed, coloured surface from WS/fused.ply into WS/mesh.ply."""

from __future__ import annotations

import click

from .common import force_option, open_workspace, workspace_option


@click.command("mesh")
@workspace_option
@click.option("--depth", type=int, default=None,
              help="Poisson octree depth (default: from the point spacing and the scene's extent).")
@click.option("--max-depth", type=int, default=10, show_default=True,
              help="Upper bound on the automatic depth (memory and time grow ~4x per level).")
@click.option("--density-drop", type=float, default=None,
              help="Drop surface whose Poisson density is this many octree levels below the median "
                   "(0 = off).")
@click.option("--trim-cells", type=float, default=None,
              help="Drop surface farther than this many octree cells from the nearest fused point.")
@click.option("--trim-spacings", type=float, default=None,
              help="Also keep surface within this many local sample spacings of a point where the cloud is "
                   "sparse (more complete, more invented surface; 0 = off).")
@click.option("--trim-normals", type=float, default=None,
              help="Also drop surface whose nearby fused normals disagree with it: mean |cos| below this "
                   "(0.5 = 60 degrees; 0 = off).")
@click.option("--trim-split/--no-trim-split", default=None,
              help="Split Poisson's long edges before the distance trim, so the coarse surface "
                   "through sparse points is kept within the trim radius (default on; --no-trim-split: trim "
                   "Poisson's vertices).")
@click.option("--vis-free", type=int, default=None, metavar="N",
              help="Also drop surface that at least N views saw through (in front of their confident depth "
                   "by more than --vis-rel, and more such views than views that saw surface there; 0 = off).")
@click.option("--vis-rel", type=float, default=None,
              help="Relative depth tolerance of --vis-free (default 0.005 = 0.5 % of depth).")
@click.option("--vis-conf", type=float, default=None,
              help="Depth pixels with confidence below this say nothing to --vis-free (default 0.4).")
@click.option("--simplify", type=int, default=None, metavar="N", help="Decimate to at most N triangles.")
@force_option
def command(workspace, depth, max_depth, density_drop, trim_cells, trim_spacings, trim_normals, trim_split,
            vis_free, vis_rel, vis_conf, simplify, force) -> None:
    """Screened Poisson surface of WS/fused.ply, trimmed to where views looked -> WS/mesh.ply.

    Uses the fused point normals. The octree depth follows the scene's scale; surface the points
    do not support (low Poisson density, or far from every fused point) is cut away. Writes
    WS/mesh.ply (binary PLY with vertex colours and normals) and WS/mesh/preview.png.
    """
    from pipelines import mesh

    given = dict(density_drop=density_drop, trim_cells=trim_cells, trim_spacings=trim_spacings,
                 trim_normals=trim_normals, trim_split=trim_split, vis_free=vis_free, vis_rel=vis_rel,
                 vis_conf=vis_conf)
    conf = mesh.MeshConf(depth=depth, max_depth=max_depth, simplify=simplify,
                         **{k: v for k, v in given.items() if v is not None})
    mesh.run(open_workspace(workspace), conf, force=force)
