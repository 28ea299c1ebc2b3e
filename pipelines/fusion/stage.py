"""The fuse stage: per-view depth maps -> one filtered, coloured point cloud (`WS/fused.ply`).

Three geometric filters, each the release's (shared/reference/gomvs.md 3.4-3.6), after a
photometric filter on the depth stage's confidences:

- ``standard``  MVSNet / IterMVS check against each source view: reprojection error < ``reproj_px``
  and relative depth error < ``rel_depth``; kept with >= ``min_views`` consistent sources; depth
  averaged over the consistent views (ETH3D preset).
- ``dynamic``   D2HC-RMVSNet dynamic consistency as GoMVS's ``dynamic_fusion.py``: levels
  i = 2..10, pixel error < i/4, relative depth error < i/1300; kept if count at the loosest
  level >= ``min_views`` or count at any level i >= i; depth averaged over the views consistent
  at the loosest level (TNT preset, and the default). For the training-free methods' maps the
  default adds level 1 with one source (``dyn_two_view``), so surface seen by only two views
  survives when the two agree closely, and makes the depth levels parallax-aware (``dyn_depth_cap``;
  filters.level_index): on a narrow baseline a level's depth tolerance is what its pixel tolerance
  can resolve, not 1/1300. GoMVS and imported maps fuse by the release's rule (resolve_auto).
- ``o3d``       GeoMVSNet's DTU filter: a view (the reference itself included) is consistent when the
  3-D distance between the reference point and that view's point is < ``dist_3d``; kept with
  >= ``min_views`` consistent views; output point = mean of the consistent points (DTU preset).

It streams: reference views are visited in a bandwidth-reducing order of the pair graph and each
view's depth (+ camera, image) is held in a cache that evicts the entry needed furthest in the
future, so with a cache as large as the pair graph's working set every view is read once per pass,
and memory does not grow with the number of views (the cloud is streamed to disk as it is made).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from typing import Literal

import numpy as np

from .. import log
from ..errors import GomvsError
from ..lazy import lazy_import
from ..preview import cloud_png
from ..workspace import StageResult, Workspace, exclusive
from .views import (
    ArraySource,
    MemorySink,
    PlySink,
    Source,
    View,
    ViewCache,
    WorkspaceSource,
    depth_camera,
    reference_order,
)

# Loaded when fusion computes, not for a cache hit (see pipelines/lazy.py).
cv2 = lazy_import("cv2")
torch = lazy_import("torch")
ff = lazy_import("pipelines.fusion.filters")

# ---------------------------------------------------------------------------------------- config
# GoMVS dynamic_fusion.py per-scene photometric thresholds (t0, t1, t2), reference 3.5.
TNT_SCENES: dict[str, tuple[float, float, float]] = {
    "Family": (0.5, 0.5, 0.5), "Francis": (0.5, 0.8, 0.5), "Horse": (0.4, 0.3, 0.2),
    "Lighthouse": (0.6, 0.7, 0.6), "M60": (0.9, 0.7, 0.3), "Panther": (0.5, 0.9, 0.3),
    "Playground": (0.0, 0.9, 0.0), "Train": (0.7, 0.6, 0.6), "Auditorium": (0.0, 0.0, 0.0),
    "Ballroom": (0.2, 0.3, 0.3), "Courtroom": (0.0, 0.2, 0.2), "Museum": (0.3, 0.3, 0.3),
    "Palace": (0.3, 0.4, 0.4), "Temple": (0.3, 0.5, 0.5),
}


@dataclass
class FuseConf:
    """Options of `gomvs fuse`; every field is recorded in the stage manifest (except runtime ones)."""

    preset: str = "default"
    """Name of the preset these values came from (default, dtu, tnt, eth3d)."""
    method: Literal["standard", "dynamic", "o3d"] = "dynamic"
    """Geometric filter: standard reprojection check, dynamic consistency, or DTU 3-D distance."""
    conf_thresh: float | None = None
    """Photometric filter: keep pixels whose confidence (product of the stage confidences) > this.
    None = what the depth stage recorded for its method (GoMVS 0.03 as the release, classic 0.3)."""
    stage_conf_thresh: tuple[float, float, float] | None = None
    """Per-stage thresholds (t0, t1, t2) as in the release's table: conf_3 > t2, conf_1 > t1, conf_2 > t0.
    Replaces conf_thresh. Without per-stage files the product is tested against t0*t1*t2."""
    reproj_px: float = 1.0
    """standard: max forward-backward reprojection error in pixels."""
    rel_depth: float = 0.01
    """standard: max relative depth error |d' - d| / d."""
    min_views: int = 5
    """Views needed: standard = consistent sources; dynamic = sources consistent at the loosest level
    (thres_view); o3d = consistent views counting the reference itself (num_consist)."""
    dyn_pix_base: float = 0.25
    """dynamic: level i allows pixel error < i * this (release 1/4)."""
    dyn_depth_base: float = 1.0 / 1300.0
    """dynamic: level i allows relative depth error < i * this (release 1/1300)."""
    dyn_max_level: int = 10
    """dynamic: loosest level (release 10)."""
    dyn_two_view: bool | None = None
    """dynamic: also keep a pixel that one source confirms at level 1 (< dyn_pix_base px and
    dyn_depth_base), i.e. surface seen by only two views, which the release's rule (>= 2 sources
    from level 2 on) always drops. None = on for the training-free methods' depth (TRAINING_FREE,
    from the depth manifest), off for GoMVS and imported maps, which then fuse as the release does."""
    dyn_see_through: float = 0.02
    """dyn_two_view: a point one source confirms is still dropped when another source's depth at it lies
    more than this (relative) beyond it, i.e. that source sees through it (speckle on dark backgrounds)."""
    dyn_depth_cap: float | None = None
    """dynamic, parallax-aware: a level's relative depth tolerance per unit level is the depth change
    that moves the point dyn_pix_base pixels in the source, within [dyn_depth_base, this]; so narrow
    baselines (video) are not held to a depth agreement they cannot resolve. <= dyn_depth_base: the
    release's fixed dyn_depth_base (the tnt preset). None = 0.002 for the training-free methods'
    depth, the release's levels for GoMVS and imported maps (FOR_TRAINING_FREE)."""
    dist_3d: float = 0.2
    """o3d: max 3-D distance between the reference point and another view's point (scene units; DTU mm)."""
    o3d_views: Literal["all", "pairs"] = "all"
    """o3d: test against every view (the release) or only the pair.txt sources plus the view itself."""
    o3d_release_sampling: bool = False
    """o3d: reproduce GeoMVSNet's half-pixel grid_sample slip (for comparisons with the release only)."""
    max_sources: int | None = None
    """Use at most this many pair.txt sources per view (None = all)."""
    views: tuple[int, ...] | None = None
    """Reference views to fuse (None = every view with a depth map); sources are always all views."""
    normals: Literal["auto", "depth"] = "auto"
    """auto = from the normal maps in WS/normals when present, else from depth; depth = always from depth."""
    extras: bool = True
    """Write per-point 'views' (consistent views incl. the reference) and 'confidence' PLY properties."""
    device: str = field(default="auto", metadata={"runtime": True})
    """auto (CUDA when available), cpu or cuda. Does not change results beyond rounding."""
    cache_mb: int = field(default=1500, metadata={"runtime": True})
    """Memory for cached views; with enough for the pair graph's working set each view is read once."""
    threads: int = field(default=1, metadata={"runtime": True})
    """torch CPU threads. The filters are memory-bound elementwise passes: a second thread gains
    little, and on a loaded machine OpenMP barriers made every op ~20 ms instead of ~0.3 ms."""

    def options(self) -> dict:
        """Effective options for the manifest / cache key (runtime-only fields left out)."""
        skip = {f for f, v in self.__dataclass_fields__.items() if v.metadata.get("runtime")}
        return {k: v for k, v in asdict(self).items() if k not in skip}


# What the options left at None become, by the depth manifest's method. The training-free methods'
# maps get the two rules the release lacks: dyn_two_view (on 7 held-out 640x480 scenes F rose at 1, 2
# and 5 cm on every one, street 0.55 -> 0.63 at 1 cm, for at most 0.026 of precision at 2 cm; DTU
# scan 24 mask coverage 0.946 -> 0.960) and parallax-aware levels (README, Fusion). GoMVS and imported
# maps (and fuse_arrays, which has no manifest) fuse exactly as the release does.
TRAINING_FREE = ("classic", "classic-sweep")
FOR_TRAINING_FREE = dict(dyn_two_view=True, dyn_depth_cap=0.002)
FOR_RELEASE = dict(dyn_two_view=False, dyn_depth_cap=0.0)


def resolve_auto(conf: FuseConf, depth_method: str | None) -> FuseConf:
    """The FuseConf with its None (auto) options filled in for maps of ``depth_method``."""
    fill = FOR_TRAINING_FREE if depth_method in TRAINING_FREE else FOR_RELEASE
    return replace(conf, **{k: v for k, v in fill.items() if getattr(conf, k) is None})


# Product-confidence threshold when the depth stage recorded none: the release's 0.03 (gomvs.md 3.4).
DEFAULT_CONF = 0.03

PRESETS: dict[str, dict] = {
    # Generic photos: dynamic consistency with a lenient product threshold.
    "default": dict(method="dynamic", conf_thresh=None, min_views=5),
    # GoMVS test_dtu.sh: --filter_method o3d (prob 0.03 on the product, 0.2 mm, 3 incl. self, all views).
    "dtu": dict(method="o3d", conf_thresh=0.03, dist_3d=0.2, min_views=3, o3d_views="all"),
    # GoMVS dynamic_fusion.sh: thres_view 5, per-stage thresholds (the release's DTU row when no scene given).
    "tnt": dict(method="dynamic", stage_conf_thresh=(0.3, 0.3, 0.3), min_views=5, dyn_depth_cap=0.0),
    # IterMVS eval_eth.sh: 1 px, 1 %, photo 0.3, 2 consistent views (most test scenes).
    "eth3d": dict(method="standard", conf_thresh=0.3, reproj_px=1.0, rel_depth=0.01, min_views=2),
}


def make_conf(preset: str = "default", scene: str | None = None, **overrides) -> FuseConf:
    """A preset's FuseConf with overrides (None values ignored); ``scene`` picks a TNT table row."""
    if preset not in PRESETS:
        raise GomvsError(f"unknown fusion preset '{preset}'; choose one of {', '.join(PRESETS)}")
    values = dict(PRESETS[preset], preset=preset)
    if scene is not None:
        if scene not in TNT_SCENES:
            raise GomvsError(f"unknown Tanks and Temples scene '{scene}'; known: {', '.join(TNT_SCENES)}")
        values["stage_conf_thresh"] = TNT_SCENES[scene]
    values.update({k: v for k, v in overrides.items() if v is not None})
    if overrides.get("conf_thresh") is not None and overrides.get("stage_conf_thresh") is None:
        values["stage_conf_thresh"] = None  # an explicit product threshold replaces a preset's per-stage one
    try:
        return FuseConf(**values)
    except TypeError as e:
        raise GomvsError(f"fusion options: {e}") from None


# ---------------------------------------------------------------------------------------- core
def _device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise GomvsError("--device cuda: no CUDA device is available; use --device cpu")
    return torch.device(name)


def fuse(source: Source, pairs: dict[int, list[int]], conf: FuseConf, sink) -> dict:
    """Fuse every reference view of ``source`` into ``sink`` (``sink.add(chunk)``); returns statistics.

    ``pairs`` maps a view to its source views (file order; missing views are dropped here).
    """
    if conf.conf_thresh is None:
        conf = replace(conf, conf_thresh=DEFAULT_CONF)
    conf = resolve_auto(conf, None)  # run() has filled these from the depth manifest already
    threads = torch.get_num_threads()
    torch.set_num_threads(max(1, conf.threads))
    try:
        with torch.inference_mode():
            return _fuse(source, pairs, conf, sink)
    finally:
        torch.set_num_threads(threads)


def _fuse(source: Source, pairs: dict[int, list[int]], conf: FuseConf, sink) -> dict:
    dev = _device(conf.device)
    have = set(source.ids)
    srcs = {v: [s for s in pairs.get(v, []) if s in have and s != v][:conf.max_sources] for v in source.ids}
    refs = [v for v in reference_order(source.ids, srcs) if conf.views is None or v in set(conf.views)]
    if not refs:
        raise GomvsError(f"none of the requested --views {list(conf.views or [])} has a depth map")
    o3d = conf.method == "o3d"
    others = (lambda v: [s for s in source.ids if s != v]) if o3d and conf.o3d_views == "all" else srcs.get
    schedule = [[r] + others(r) for r in refs]
    stage_warned = [False]

    def photo(v: int, depth: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        c, stages = source.confidence(v)
        st = conf.stage_conf_thresh
        if st is not None and stages is None:
            if not stage_warned[0]:
                log.warn("per-stage confidences (confidence/XXXXXXXX_1.pfm ..) are missing: testing the product "
                         f"against t0*t1*t2 = {np.prod(st):.3g} instead")
                stage_warned[0] = True
            return ff.photometric_mask(depth, c, float(np.prod(st))), c
        return ff.photometric_mask(depth, c, conf.conf_thresh, stages, st), c

    def loader(v: int) -> View:
        depth, cam, img = source.load(v)
        cam = depth_camera(depth, cam, img.shape[:2] if img is not None else None, source.where(v))
        depth = np.nan_to_num(depth, nan=0.0, posinf=0.0, neginf=0.0)
        with_depth = int((depth > 0).sum())
        if o3d:  # the release zeroes low-confidence depth in every view before comparing points
            depth = np.where(photo(v, depth)[0], depth, 0.0).astype(np.float32)
        return View(torch.from_numpy(depth).to(dev), cam.K, cam.extrinsic, img, with_depth=with_depth)

    cache = ViewCache(loader, schedule, conf.cache_mb * 2**20)
    stats = dict(views=len(refs), pixels=0, photometric=0, points=0)
    for step, r in enumerate(log.track(refs, "fusing views")):
        ref = cache.get(r, step)
        h, w = ref.depth.shape
        mask, c = photo(r, ref.depth.cpu().numpy())
        stats["pixels"] += ref.with_depth
        stats["photometric"] += int(mask.sum())
        idx = torch.from_numpy(np.flatnonzero(mask)).to(dev)
        if idx.numel():
            chunk = _fuse_reference(ref, idx, [cache.get(s, step) for s in others(r)], conf, dev)
            if chunk is not None:
                chunk = _finish(chunk, r, ref, c, source.normal(r) if conf.normals == "auto" else None, (h, w))
                stats["points"] += len(chunk["xyz"])
                sink.add(chunk)
        cache.end_step(step)
    stats.update(reads=cache.reads, cache_peak_mb=round(cache.peak_bytes / 2**20, 1))
    return stats


def _fuse_reference(ref: View, idx: torch.Tensor, others: list[View], conf: FuseConf, dev) -> dict | None:
    """Geometric filter of one reference view's candidate pixels idx [N] (flat indices)."""
    h, w = ref.depth.shape
    d = ref.depth.view(-1)[idx]
    x, y = (idx % w).float(), (idx // w).float()
    if conf.method == "o3d":
        if ref.xyz is None:
            ref.xyz = ff.world_points(ref.depth, ref.K, ref.E)
        pts = ref.xyz.view(3, -1)[:, idx]  # [3,N]
        count = torch.zeros(len(idx), device=dev)
        acc = torch.zeros_like(pts)
        for v in [ref] + others:
            if v.xyz is None:
                v.xyz = ff.world_points(v.depth, v.K, v.E)
            dist2, q = ff.o3d_distance(pts, v.K, v.E, v.xyz, conf.o3d_release_sampling)
            ok = (dist2 < conf.dist_3d ** 2).float()
            count += ok
            acc.addcmul_(q, ok)
        keep = count >= conf.min_views
        if not keep.any():
            return None
        return dict(idx=idx[keep], xyz=(acc[:, keep] / count[keep]).T, count=count[keep])
    xyd = torch.stack([x * d, y * d, d])  # [3,N]
    neg_xy, inv_d = torch.stack([-x, -y]), d.reciprocal()
    dynamic = conf.method == "dynamic"
    L = conf.dyn_max_level if dynamic else 1
    base = (conf.dyn_pix_base, conf.dyn_depth_base) if dynamic else (conf.reproj_px, conf.rel_depth)
    hist = torch.zeros(L + 1, len(idx), device=dev)  # row k: sources with floor(r) = k
    ones = torch.ones(1, len(idx), device=dev)
    dsum = torch.zeros_like(d)
    aware = dynamic and conf.dyn_depth_cap > conf.dyn_depth_base
    two_view = dynamic and bool(conf.dyn_two_view)
    # One source is weak evidence: where another source sees through the point (its depth there is
    # farther), the point is not kept on one source (random agreements on a dark background).
    past = torch.zeros(len(idx), dtype=torch.bool, device=dev) if two_view else None
    for s in others:
        mats = [m.to(dev) for m in ff.pair_transforms(ref.K, ref.E, s.K, s.E, tuple(s.depth.shape))]
        ep2, ed2, d_re, *extra = ff.reproject(xyd, neg_xy, inv_d, s.depth, mats, parallax=aware,
                                              seen_past=conf.dyn_see_through if two_view else None)
        k = ff.level_index(ep2, ed2, base[0], base[1], L, extra[0] if aware else None, conf.dyn_depth_cap)
        hist.scatter_add_(0, k[None], ones)
        # depth average over the views consistent at the loosest level; masked_fill, not * (k < L):
        # a pixel landing on the source's camera plane has d_re inf or NaN, and inf * 0 = NaN
        dsum += d_re.masked_fill(k >= L, 0.0)
        if two_view:
            past |= extra[-1]
    if dynamic:
        keep, count = ff.dynamic_keep(hist, conf.min_views, ~past if two_view else None)
    else:
        count = hist[0]
        keep = count >= conf.min_views
    if not keep.any():
        return None
    count = count[keep]
    d_avg = (d[keep] + dsum[keep]) / (count + 1)
    Kinv = torch.from_numpy(np.linalg.inv(ref.K).astype(np.float32)).to(dev)
    Einv = torch.from_numpy(np.linalg.inv(ref.E).astype(np.float32)).to(dev)
    cam = (Kinv @ torch.stack([x[keep], y[keep], torch.ones_like(d_avg)])) * d_avg
    xyz = torch.addmm(Einv[:3, 3:], Einv[:3, :3], cam).T
    return dict(idx=idx[keep], xyz=xyz, count=count + 1)


def _finish(chunk: dict, r: int, ref: View, c: np.ndarray | None, normal: np.ndarray | None, hw) -> dict:
    """Colours, world normals, confidence and provenance for one reference view's kept points."""
    h, w = hw
    idx_t = chunk["idx"]
    idx = idx_t.cpu().numpy()
    ys, xs = idx // w, idx % w
    if ref.rgb is not None:
        hi, wi = ref.rgb.shape[:2]  # depth pixel x <-> image pixel x * wi / w (plain K scaling)
        yi = np.clip(np.rint(ys * (hi / h)).astype(np.int64), 0, hi - 1)
        xi = np.clip(np.rint(xs * (wi / w)).astype(np.int64), 0, wi - 1)
        rgb = ref.rgb[yi, xi]
    else:
        rgb = np.full((len(idx), 3), 200, np.uint8)
    n_cam = ff.normals_at(ref.depth, ref.K, idx_t).cpu().numpy()
    if normal is not None:
        if normal.shape[1:] != (h, w):  # released maps may be at another resolution: nearest resize
            normal = np.stack([cv2.resize(ch, (w, h), interpolation=cv2.INTER_NEAREST) for ch in normal])
        given = normal.reshape(3, -1)[:, idx]
        ok = np.abs(given).sum(0) > 0
        n_cam[:, ok] = given[:, ok] / np.maximum(np.linalg.norm(given[:, ok], axis=0), 1e-8)
    normals = (ref.E[:3, :3].T @ n_cam).T.astype(np.float32)  # camera -> world (rotation only)
    return dict(xyz=chunk["xyz"].cpu().numpy().astype(np.float32), rgb=rgb, normals=normals,
                count=chunk["count"].cpu().numpy().astype(np.int32),
                confidence=(c.reshape(-1)[idx] if c is not None else np.ones(len(idx))).astype(np.float32),
                view=np.full(len(idx), r, np.int32), pixel=idx.astype(np.int64))


# ---------------------------------------------------------------------------------------- entry points
def _pairs_dict(pairs) -> dict[int, list[int]]:
    """Accept io.Pairs ({ref: [(src, score)]}), {ref: [src]} or a list of source lists."""
    items = pairs.items() if isinstance(pairs, dict) else enumerate(pairs)
    return {int(r): [int(s[0]) if isinstance(s, (tuple, list)) else int(s) for s in srcs] for r, srcs in items}


def fuse_arrays(depths, confs, cams, images, pairs, conf: FuseConf | None = None, normals=None,
                stage_confs=None) -> dict:
    """Fuse in-memory views (lists indexed by view number; a None depth = missing view).

    depths: [H,W] float z-depth (0 = none); confs: [H,W] product confidence or None (list or None);
    cams: io.Camera with K at the image's resolution (at the depth's when ``images`` is None);
    images: uint8 [Hi,Wi,3] or None; pairs: {ref: [src, ...]} (or io.Pairs); normals: camera-frame
    [3,H,W] or None; stage_confs: (conf_1, conf_2, conf_3) per view or None.
    Returns dict(xyz [N,3] f32, rgb [N,3] u8, normals [N,3] f32, count [N] i32 (consistent views
    incl. the reference), confidence [N] f32, view [N] i32 and pixel [N] i64 (flat index in the
    reference depth map: where each point came from), stats).
    """
    conf = conf or FuseConf()
    sink = MemorySink()
    stats = fuse(ArraySource(depths, confs, cams, images, normals, stage_confs), _pairs_dict(pairs), conf, sink)
    out = sink.result()
    out["stats"] = stats
    return out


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
    pairs = _pairs_dict(ws.pairs())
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


__all__ = ["FuseConf", "PRESETS", "TNT_SCENES", "make_conf", "fuse", "fuse_arrays", "run"]
