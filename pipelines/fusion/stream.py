"""The fusion loop: stream reference views through the geometric filter into a sink.


It streams: reference views are visited in a bandwidth-reducing order of the pair graph and each
view's depth (+ camera, image) is held in a cache that evicts the entry needed furthest in the
future, so with a cache as large as the pair graph's working set every view is read once per pass,
and memory does not grow with the number of views (the cloud is streamed to disk as it is made).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from .. import log
from ..errors import GomvsError
from ..lazy import lazy_import
from .options import DEFAULT_CONF, FuseConf, resolve_auto
from .views import ArraySource, MemorySink, Source, View, ViewCache, depth_camera, reference_order

# Loaded when fusion computes, not for a cache hit (see pipelines/lazy.py).
cv2 = lazy_import("cv2")
torch = lazy_import("torch")
ff = lazy_import("pipelines.fusion.filters")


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
        rp = ff.reproject(xyd, neg_xy, inv_d, s.depth, mats, parallax=aware,
                          seen_past=conf.dyn_see_through if two_view else None)
        k = ff.level_index(rp.ep2, rp.ed2, base[0], base[1], L, rp.par2, conf.dyn_depth_cap)
        hist.scatter_add_(0, k[None], ones)
        # depth average over the views consistent at the loosest level; masked_fill, not * (k < L):
        # a pixel landing on the source's camera plane has d_re inf or NaN, and inf * 0 = NaN
        dsum += rp.depth.masked_fill(k >= L, 0.0)
        if two_view:
            past |= rp.seen_past
    if dynamic:
        keep, count = ff.dynamic_keep(hist, conf.min_views, ~past if two_view else None,
                                      conf.dyn_two_view_level)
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


def pairs_dict(pairs) -> dict[int, list[int]]:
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
    stats = fuse(ArraySource(depths, confs, cams, images, normals, stage_confs), pairs_dict(pairs), conf, sink)
    out = sink.result()
    out["stats"] = stats
    return out


__all__ = ["fuse", "fuse_arrays", "pairs_dict"]
