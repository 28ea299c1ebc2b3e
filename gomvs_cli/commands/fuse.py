"""`gomvs fuse`: confidence + geometric filtering of the depth maps into WS/fused.ply."""

from __future__ import annotations

import click

from pipelines.errors import GomvsError

from .common import force_option, open_workspace, parse_views, verify_option, workspace_option


def _triple(spec: str | None) -> tuple[float, float, float] | None:
    if spec is None:
        return None
    try:
        vals = tuple(float(v) for v in spec.split(","))
    except ValueError:
        vals = ()
    if len(vals) != 3:
        raise GomvsError(f"--stage-conf-thresh '{spec}': expected three numbers like 0.3,0.3,0.3")
    return vals  # type: ignore[return-value]


@click.command("fuse")
@workspace_option
@click.option("--preset", type=click.Choice(["default", "dtu", "tnt", "eth3d"]), default="default",
              show_default=True,
              help="Filter settings of a release script: dtu = GeoMVSNet o3d filter (0.03 prob, 0.2 mm, "
                   "3 views incl. self), tnt = dynamic fusion (per-stage 0.3, 5 views), eth3d = IterMVS "
                   "check (1 px, 1 %, prob 0.3, 2 views), default = dynamic fusion, confidence threshold "
                   "from the depth method (GoMVS 0.03, classic 0.3).")
@click.option("--scene", default=None, help="Tanks and Temples scene name: use the release's per-scene "
                                            "photometric thresholds (e.g. Family, Horse, Auditorium).")
@click.option("--dynamic", "method", flag_value="dynamic", default=None,
              help="Dynamic consistency (levels 2..10: px < i/4, rel. depth < i/1300; with --two-view also "
                   "level 1).")
@click.option("--standard", "method", flag_value="standard",
              help="Standard check: --reproj-px and --rel-depth.")
@click.option("--o3d", "method", flag_value="o3d", help="DTU 3-D distance filter: --dist-3d.")
@click.option("--conf-thresh", type=float, default=None,
              help="Keep pixels whose confidence (product of the stage confidences) is above this.")
@click.option("--stage-conf-thresh", default=None,
              help="Per-stage thresholds t0,t1,t2 as in the release's table (conf_3>t2, conf_1>t1, "
                   "conf_2>t0); replaces --conf-thresh.")
@click.option("--reproj-px", type=float, default=None,
              help="Standard check: max reprojection error in pixels.")
@click.option("--rel-depth", type=float, default=None, help="Standard check: max relative depth error.")
@click.option("--min-views", type=int, default=None,
              help="Consistent views needed: sources (standard), sources at the loosest level (dynamic), "
                   "views incl. the reference (o3d).")
@click.option("--dyn-pix-base", type=float, default=None,
              help="Dynamic: level i allows a pixel error < i x this (release 0.25).")
@click.option("--dyn-depth-base", type=float, default=None,
              help="Dynamic: level i allows a relative depth error < i x this (release 1/1300 = 0.000769).")
@click.option("--two-view/--no-two-view", default=None,
              help="Dynamic: also keep surface seen by only two views when its one source agrees at level 1 "
                   "(< 0.25 px, < 1/1300); default: on for the training-free depth methods, off for "
                   "GoMVS and imported depth maps (the release's rule).")
@click.option("--dyn-depth-cap", type=float, default=None,
              help="Dynamic: parallax-aware levels; per level the relative depth tolerance is what "
                   "--dyn-pix-base pixels of parallax in the source mean, between --dyn-depth-base and this "
                   "(default: 0.002 for the training-free depth methods, 0 = the release's fixed levels for "
                   "GoMVS and imported maps, and --preset tnt).")
@click.option("--dist-3d", type=float, default=None,
              help="o3d filter: max 3-D distance, scene units (DTU: mm).")
@click.option("--o3d-views", type=click.Choice(["all", "pairs"]), default=None,
              help="o3d filter: compare with every view (release) or only pair.txt sources.")
@click.option("--max-sources", type=int, default=None,
              help="Use at most this many pair.txt sources per view.")
@click.option("--views", default=None, help="Reference views to fuse, e.g. 0,3,5-8 (default: all).")
@click.option("--normals", type=click.Choice(["auto", "depth"]), default=None,
              help="Point normals from WS/normals when present (auto) or always from the depth maps.")
@click.option("--no-extras", is_flag=True,
              help="Leave out the per-point 'views' and 'confidence' PLY properties.")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto", show_default=True,
              help="Where the filters run.")
@force_option
@verify_option
def command(workspace, preset, scene, method, conf_thresh, stage_conf_thresh, reproj_px, rel_depth, min_views,
            dyn_pix_base, dyn_depth_base, two_view, dyn_depth_cap, dist_3d, o3d_views, max_sources, views,
            normals, no_extras, device, force) -> None:
    """Filter the depth maps (confidence, then geometric consistency) and fuse them into WS/fused.ply.

    Writes WS/fused.ply (binary PLY: xyz, rgb, normals, views, confidence) and a rendered preview
    WS/fuse/preview.png. The effective thresholds are recorded in WS/fuse/manifest.json.
    """
    from pipelines import fusion

    views_list = parse_views(views)
    conf = fusion.make_conf(
        preset, scene=scene, method=method, conf_thresh=conf_thresh,
                            stage_conf_thresh=_triple(stage_conf_thresh),
        reproj_px=reproj_px, rel_depth=rel_depth, min_views=min_views, dyn_pix_base=dyn_pix_base,
        dyn_depth_base=dyn_depth_base, dyn_two_view=two_view, dyn_depth_cap=dyn_depth_cap, dist_3d=dist_3d,
        o3d_views=o3d_views, max_sources=max_sources, views=tuple(views_list) if views_list else None,
                            normals=normals,
        extras=False if no_extras else None, device=device)
    fusion.run(open_workspace(workspace), conf, force=force)
