"""The fuse stage: per-view depth maps -> one filtered, coloured point cloud (`WS/fused.ply`).

:func:`run` reads the workspace's depth maps, confidences, cameras, images, pair.txt and normals, fills
the options the depth stage decides (its confidence threshold, the auto rules of
:func:`.options.resolve_auto`), streams the views through :func:`.stream.fuse` into ``fused.ply`` and
writes a preview. The filters are described in :mod:`.options`.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from .. import log
from ..errors import GomvsError
from ..preview import cloud_png
from ..workspace import StageResult, Workspace, exclusive
from .options import DEFAULT_CONF, FuseConf, resolve_auto
from .stream import fuse, pairs_dict
from .views import PlySink, WorkspaceSource, depth_camera


def _empty_advice(conf: FuseConf, stats: dict) -> str:
    photo = stats["photometric"] / max(stats["pixels"], 1)
    if photo < 1e-3:
        return (f"the photometric filter removed {100 * (1 - photo):.1f} % of the depth pixels: lower "
                f"--conf-thresh (now {conf.conf_thresh}) or --stage-conf-thresh (now {conf.stage_conf_thresh})")
    geo = {"standard": f"raise --reproj-px (now {conf.reproj_px}) / --rel-depth (now {conf.rel_depth})",
           "dynamic": "check that the cameras match the depth maps (wrong scale or pose?)",
           "o3d": f"raise --dist-3d (now {conf.dist_3d}, in scene units: DTU is mm)"}[conf.method]
    return f"no pixel passed the geometric filter ({conf.method}): lower --min-views (now {conf.min_views}) or {geo}"


@exclusive
def run(ws: Workspace, conf: FuseConf | None = None, force: bool = False) -> StageResult:
    """The fuse stage: WS/depth (+ confidence, cams, images, pair.txt, normals) -> WS/fused.ply.

    Returns whether it ran (and the manifest) or was cached."""
    conf = conf or FuseConf()
    timer = log.Timer()
    ws.require_scene()
    upstream = {"sfm": ws.require_key("sfm", f"run `gomvs sfm IMAGES -w {ws.root}` or `gomvs import` first"),
                "depth": ws.require_key("depth", f"run `gomvs depth -w {ws.root}` first (or `gomvs import SCENE -w "
                                                 f"{ws.root}` of a scene with depth maps made elsewhere)")}
    if conf.normals == "auto":
        upstream["normals"] = ws.key("normals")
    if conf.conf_thresh is None and conf.stage_conf_thresh is None:
        # Confidence scales differ between depth methods: the depth stage says which threshold fits.
        conf = replace(conf, conf_thresh=(ws.manifest("depth") or {}).get("fusion_conf_thresh", DEFAULT_CONF))
    conf = resolve_auto(conf, (ws.manifest("depth") or {}).get("method"))
    stage = ws.begin("fuse", conf.options(), upstream, force)
    if stage is None:
        log.summary("fuse", "cached", timer.elapsed, str(ws.fused_path))
        return ws.hit("fuse")
    source = WorkspaceSource(ws, conf.normals == "auto")
    pairs = pairs_dict(ws.pairs())
    refs = [v for v in source.ids if conf.views is None or v in set(conf.views)]
    sink = PlySink(stage.out("fused.ply"), conf.extras, len(refs))
    try:
        stats = fuse(source, pairs, conf, sink)
    except BaseException:
        sink.discard()
        raise
    if stats["points"] == 0:
        sink.discard()
        raise GomvsError(f"{ws.root}: fusion kept no points, so no cloud was written; {_empty_advice(conf, stats)}")
    sink.close()
    xyz = np.concatenate([s[0] for s in sink.sample])
    rgb = np.concatenate([s[1] for s in sink.sample])
    first = source.load(refs[0])
    cam = depth_camera(first[0], first[1], first[2].shape[:2] if first[2] is not None else None, source.where(refs[0]))
    cloud_png(stage.out("fuse", "preview.png"), xyz, rgb, cam.K, cam.extrinsic, first[0].shape)
    stats["seconds"] = round(timer.elapsed, 2)
    result = stage.commit({"stats": stats})
    log.summary("fuse", f"{stats['points']:,} points from {stats['views']} views", timer.elapsed, str(ws.fused_path))
    return result


__all__ = ["run"]
