"""The training-free depth methods end to end: synthetic scenes of every kind and look, and the real sets.

For each scene and each method (default: the new `classic` and the previous `classic-sweep`, side by
side in one run) the chain `import -> depth -> fuse` runs with default options in its own workspace,
the depth stage in a fresh child process (so its peak RSS is its own). Printed per scene and method:

  F@1/2/5cm  fused-cloud F-score against the exact GT mesh / seen surface (synthetic scenes; metres).
             Scenes wider than 10 units (street ~45, room ~14) are also scored in the issue's 5-10 m
             regime, thresholds x extent/10, in a table after the summary
  P@2        precision at 2 cm
  px<1%      share of ALL GT pixels (every view) whose written depth is within 1 % (no estimate = miss)
  med%       median relative error over all GT pixels (a missing depth counts as an infinite error)
  cover      share of GT pixels whose confidence passes the fusion threshold of the method's manifest
  s/view     depth-stage wall seconds per view (torch threads as the method sets them; --workers N
             runs N depth processes), and the load average at the end of the stage (the machine is
             shared: compare rows of one run)
  cpu/v      CPU seconds per view of the depth stage, its worker processes included (their
             start-up imports excepted)
  MB         peak RSS of the depth process (with --workers: the largest of it and its workers)

Real sets (../shared/data; skipped when absent):
  dtu-scan24-masks   20 DTU views at 800x600: mask precision (share of fused points inside the object
                     mask of every view whose frame they project into) and mask coverage (share of mask
                     pixels hit by a projected fused point), pooled over views. The masks are
                     silhouettes, so a point on the object lies inside the mask of every view that
                     frames it, seen or occluded: no visibility test is needed, and one (a depth test
                     against each view's own map) only drops views (0.960 -> 0.967 on the same cloud).
                     The test is strict at the silhouette: a point 1-2 px outside one view's mask
                     counts as out (the same cloud with masks grown by 2 px: 0.960 -> 0.991).
                     mPrcV: the same against only the views that see the point (issue #12's
                     wording, "the masks of the views that see them"): those whose own depth map
                     holds it, within 1 % of depth. The previous method (classic-sweep), whose day's
                     figure the issue quotes as "over 99 %", scores 0.962 strict and 0.968 this way
                     at 800x600, so neither is the issue's measure; the target is reported on both;
  hololens-office-video  20 video frames with sensor depth: share of GT pixels with a confident depth
                     (confidence above the method's fusion threshold), median relative error and
                     share within 5 % over those. The recorded poses are used as given (import keeps
                     them: this scores depth, not SfM), with the cams' generic 0.25-10 m range.
                     Then the fused cloud (default fusion, and with the release's fixed depth levels
                     `dyn_depth_cap=0`): its points' median error and share within 5 % of GT in their
                     own view, and the share of GT pixels hit by a point within 5 %.

  python benchmarks/bench_mvs.py                              # 3 kinds x looks, both methods, real sets
  python benchmarks/bench_mvs.py --kinds object --looks dark --size 320 240 --no-real   # quick look
  python benchmarks/bench_mvs.py --no-synth --real hololens   # one real set
Rendered scenes and workspaces are cached under --cache; a workspace whose depth stage is a cache hit
reuses its recorded timing. Seeds default to ones the method was not developed on.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

from bench_depth import fscore  # noqa: E402

from pipelines import io  # noqa: E402

SHARED = REPO.parent / "shared" / "data"
if not SHARED.is_dir():
    SHARED = Path("/work/shared/data")


# ----------------------------------------------------------------------------- the chain
def depth_child(ws: str, method: str, options: str, workers: str = "1") -> None:
    """Run inside a fresh process: the depth stage, then print its figures as one JSON line."""
    import resource

    from pipelines import log, parallel
    from pipelines.depth import DepthConf
    from pipelines.depth.stage import run
    from pipelines.workspace import Workspace

    log.setup(quiet=True)
    t0 = time.perf_counter()
    res = run(Workspace(ws), DepthConf(method=method, method_options=json.loads(options),
                                       parallel=parallel.ParallelConf(workers=parallel.parse_workers(workers))))
    wall = time.perf_counter() - t0
    usage = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu, rss = worker_figures(res.manifest, os.getpid())
    print(json.dumps({"ran": res.ran, "wall": wall, "views": len(res.manifest.get("views", [])),
                      "maxrss_mb": max(rss, *(u.ru_maxrss / 1024 for u in usage)),
                      "cpu": cpu + sum(u.ru_utime + u.ru_stime for u in usage),
                      "load": os.getloadavg()[0]}))


def worker_figures(manifest: dict, own_pid: int) -> tuple[float, float]:
    """(CPU seconds, peak MB) of the depth stage's worker processes, from its manifest.

    --workers N runs forkserver children: their parent is the fork server, not this process, so
    RUSAGE_CHILDREN never sees them. Each worker reports its own CPU time per item and its peak RSS;
    items run in this process (serial) are already in RUSAGE_SELF and are skipped. Worker start-up
    (imports before the first item) is not counted."""
    cpu, rss = 0.0, 0.0
    for key in [k for k in manifest if k.startswith("workers")]:  # every pass: workers_pass1, _pass2, workers
        for name, w in (manifest.get(key) or {}).items():
            if name.rsplit(":", 1)[-1] == str(own_pid):
                continue
            cpu += w.get("cpu_seconds", 0.0)
            rss = max(rss, w.get("peak_rss_mb", 0.0))
    return cpu, rss


WORKERS = "1"  # --workers of the depth stage (main() sets it)


def run_chain(scene: Path, ws: Path, method: str, options: dict | None = None, fuse: bool = True,
              imp: dict | None = None) -> dict:
    """import (ImportConf fields ``imp``) -> depth (child process) -> fuse with defaults; returns
    timing and memory figures."""
    from pipelines import log
    from pipelines.cameras import import_scene
    from pipelines.fusion import make_conf
    from pipelines.fusion import run as fuse_run
    from pipelines.workspace import Workspace

    log.setup(quiet=True)
    w = Workspace(ws)
    import_scene.run(w, import_scene.ImportConf(scene=scene, **(imp or {})))
    out = subprocess.run([sys.executable, __file__, "--child", str(ws), method, json.dumps(options or {}), WORKERS],
                         capture_output=True, text=True, cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)})
    if out.returncode != 0:
        raise RuntimeError(f"depth ({method}) failed on {scene}:\n{out.stderr[-3000:]}")
    fig = json.loads(out.stdout.strip().splitlines()[-1])
    record = ws / "bench_depth.json"
    if fig["ran"]:
        record.write_text(json.dumps(fig))
    elif record.exists():  # cache hit: the figures of the run that made these maps
        fig = json.loads(record.read_text())
    if fuse:
        fuse_run(w, make_conf())
    return fig


def depth_maps(ws: Path, v: int) -> tuple[np.ndarray, np.ndarray]:
    name = f"{v:08d}"
    return io.read_pfm(ws / "depth" / f"{name}.pfm"), io.read_pfm(ws / "confidence" / f"{name}.pfm")


def conf_thresh(ws: Path) -> float:
    """The fusion threshold the depth stage recorded for its method."""
    from pipelines.workspace import Workspace

    return float((Workspace(ws).manifest("depth") or {})["fusion_conf_thresh"])


# ----------------------------------------------------------------------------- metrics
def pixel_metrics(ws: Path, gt_of, views: list[int], thr: float, best_scale: bool = False) -> dict:
    """Pooled over views: share of GT pixels within 1 % / 5 %, median rel error (missing = inf),
    confident coverage and the median / within-5 % over the confident pixels. best_scale: each
    view's depth first times the median GT / depth ratio of its confident pixels (an oracle: the
    figures a view would get if its images agreed with its pose up to scale)."""
    rel_all, rel_conf, n_gt = [], [], 0
    for v in views:
        d, c = depth_maps(ws, v)
        g = gt_of(v, d.shape)
        m = g > 0
        k = m & (c > thr) & (d > 0)
        if best_scale and k.any():
            d = d * np.median(g[k] / d[k])
        rel = np.where(d[m] > 0, np.abs(d[m] - g[m]) / g[m], np.inf)
        rel_all.append(rel)
        rel_conf.append(rel[c[m] > thr])
        n_gt += int(m.sum())
    a, cf = np.concatenate(rel_all), np.concatenate(rel_conf)
    return {"px1": float((a < 0.01).mean()), "px5": float((a < 0.05).mean()), "med": float(np.median(a) * 100),
            "cover": len(cf) / max(n_gt, 1), "conf_med": float(np.median(cf) * 100) if len(cf) else float("nan"),
            "conf5": float((cf < 0.05).mean()) if len(cf) else float("nan")}


def fused_gt_metrics(ws: Path, gt_of, views: list[int], **fuse_options) -> dict:
    """Fuse the workspace in memory (default options + fuse_options) and score the cloud against
    per-view GT depth: accuracy of each point in the view it came from (median relative error, share
    within 5 %) and completeness (share of all GT pixels, every view, hit by a projected point within
    5 % of that view's GT depth, i.e. on the surface that view sees)."""
    from pipelines.fusion import fuse, make_conf, resolve_auto
    from pipelines.fusion.stream import pairs_dict
    from pipelines.fusion.views import MemorySink, WorkspaceSource
    from pipelines.workspace import Workspace

    w = Workspace(ws)
    sink = MemorySink()
    # the rules the depth method's maps get, as `gomvs fuse` decides them
    conf = resolve_auto(make_conf(conf_thresh=conf_thresh(ws), **fuse_options), w.manifest("depth")["method"])
    fuse(WorkspaceSource(w, True), pairs_dict(w.pairs()), conf, sink)
    cloud = sink.result()
    pts, own = cloud["xyz"].astype(np.float64), cloud["view"]
    err, hit, total = [], 0, 0
    for v in views:
        d, _ = depth_maps(ws, v)
        g = gt_of(v, d.shape)
        cam = w.camera(v)
        hi, wi = io.read_image(w.image_path(v)).shape[:2]
        K = np.asarray(cam.K, np.float64) * [[d.shape[1] / wi], [d.shape[0] / hi], [1]]
        pc = pts @ cam.extrinsic[:3, :3].T + cam.extrinsic[:3, 3]
        uv = pc @ K.T
        with np.errstate(divide="ignore", invalid="ignore"):
            x, y = np.round(uv[:, 0] / pc[:, 2]), np.round(uv[:, 1] / pc[:, 2])
        i = np.flatnonzero((pc[:, 2] > 0) & (x >= 0) & (x < g.shape[1]) & (y >= 0) & (y < g.shape[0]))
        xi, yi = x[i].astype(np.int64), y[i].astype(np.int64)
        gv = g[yi, xi]
        rel = np.abs(pc[i, 2] - gv) / np.maximum(gv, 1e-12)
        err.append(rel[(own[i] == v) & (gv > 0)])
        on = (gv > 0) & (rel < 0.05)
        covered = np.zeros(g.shape, bool)
        covered[yi[on], xi[on]] = True
        hit += int(covered.sum())
        total += int((g > 0).sum())
    e = np.concatenate(err)
    return {"points": len(pts), "med": float(np.median(e) * 100) if len(e) else float("nan"),
            "w5": float((e < 0.05).mean()) if len(e) else float("nan"), "compl": hit / max(total, 1)}


def world_metrics(ws: Path, scene: Path, gt_of, views: list[int], thr: float = 0.4) -> dict:
    """Confident depth lifted to 3D through the workspace's cams, against the GT maps lifted through
    the scene's own (recorded) cams: distance to the nearest GT point / depth. Unlike the per-pixel
    figures it does not assume the workspace's cams are the GT's (``--poses refined`` moves them),
    only its frame: the refinement keeps the given one. Per frame range: all, 1-12, 13-19."""
    from scipy.spatial import cKDTree

    def lift(d, cam):
        ys, xs = np.nonzero(d > 0)
        z = d[ys, xs]
        p = np.linalg.inv(cam.K) @ np.stack([xs, ys, np.ones_like(xs)]) * z
        return (cam.R.T @ (p - cam.t[:, None])).T, z

    rng = np.random.default_rng(0)
    tree = cKDTree(np.concatenate([lift(gt_of(v, depth_maps(ws, v)[0].shape), io.read_cam(
        scene / "cams" / f"{v:08d}_cam.txt"))[0][::3] for v in views]))
    out = {}
    for name, sub in (("all", views), ("1-12", range(1, 13)), ("13-19", range(13, 20))):
        rel = []
        for v in (u for u in views if u in sub):
            d, c = depth_maps(ws, v)
            X, z = lift(np.where(c > thr, d, 0), io.read_cam(ws / "cams" / f"{v:08d}_cam.txt"))
            k = rng.choice(len(z), min(len(z), 4000), replace=False)
            rel.append(tree.query(X[k])[0] / z[k])
        rel = np.concatenate(rel) if rel else np.zeros(0)
        out[name] = {"med": 100 * float(np.median(rel)) if len(rel) else float("nan"),
                     "w1": float(np.mean(rel < 0.01)) if len(rel) else float("nan")}
    return out


def mask_metrics(ws: Path, data: Path) -> dict:
    """DTU masks: precision of the fused points against every view's mask (and against the masks of
    the views whose depth map holds the point, within 1 %), and mask coverage."""
    pts = io.read_ply(ws / "fused.ply")["xyz"].astype(np.float64)
    inside_all = np.ones(len(pts), bool)
    inside_seen = np.ones(len(pts), bool)
    hit, total = 0, 0
    for cam_path in sorted((data / "cams").glob("*_cam.txt")):
        v = int(cam_path.name[:8])
        cam = io.read_cam(cam_path)
        mask = io.read_image(data / "masks" / f"{v:08d}.png")
        mask = (mask[..., 0] if mask.ndim == 3 else mask) > 127
        H, W = mask.shape
        pc = pts @ cam.extrinsic[:3, :3].T + cam.extrinsic[:3, 3]
        z = pc[:, 2]
        uv = pc @ np.asarray(cam.K).T
        with np.errstate(divide="ignore", invalid="ignore"):
            x, y = np.round(uv[:, 0] / z).astype(np.int64), np.round(uv[:, 1] / z).astype(np.int64)
        frame = (z > 0) & (x >= 0) & (x < W) & (y >= 0) & (y < H)
        inside_all[frame] &= mask[y[frame], x[frame]]
        depth = io.read_pfm(ws / "depth" / f"{v:08d}.pfm")
        f = np.flatnonzero(frame)
        xs, ys = (x[f] * depth.shape[1]) // W, (y[f] * depth.shape[0]) // H  # the map may be smaller
        d = depth[ys, xs]
        seen = f[(d > 0) & (np.abs(z[f] - d) < 0.01 * d)]
        inside_seen[seen] &= mask[y[seen], x[seen]]
        covered = np.zeros_like(mask)
        covered[y[frame], x[frame]] = True
        hit += int((covered & mask).sum())
        total += int(mask.sum())
    return {"mask_prec": float(inside_all.mean()) if len(pts) else 0.0, "mask_cover": hit / max(total, 1),
            "mask_prec_seen": float(inside_seen.mean()) if len(pts) else 0.0,
            "points": len(pts)}


# ----------------------------------------------------------------------------- scenes
def synth_rows(args, methods) -> list[dict]:
    from pipelines.synth import render_scene

    rows = []
    kinds, looks = args.kinds.split(","), args.looks.split(",")
    for i, kind in enumerate(kinds):
        for j, look in enumerate(looks):
            seed = args.seed + 10 * i + j
            name = f"{kind}-{look}-s{seed}"
            root = Path(args.cache) / f"{name}-{args.size[0]}x{args.size[1]}-v{args.views}"
            if not (root / "gt" / "scene.json").exists():
                render_scene(root, kind=kind, views=args.views, size=tuple(args.size), seed=seed, look=look)
            for method in methods:
                ws = Path(args.cache) / f"ws-{root.name}-{method.replace('=', '')}"
                fig = run_chain(root, ws, *method_spec(method))
                views = sorted(int(p.name[:8]) for p in (root / "cams").glob("*_cam.txt"))
                gt = lambda v, shape, root=root: _resample(io.read_pfm(root / "gt" / "depth" / f"{v:08d}.pfm"), shape)  # noqa: E731
                r = pixel_metrics(ws, gt, views, conf_thresh(ws))
                cloud = io.read_ply(ws / "fused.ply")["xyz"]
                f = fscore(cloud, root)
                scale = issue_scale(root)
                if scale != 1.0:  # the same cloud and GT in the issue's units: thresholds x scale
                    fs = fscore(cloud, root, taus=tuple(t * scale for t in (0.01, 0.02, 0.05)))
                    r.update(scale=scale, fs1=fs[0][3], fs2=fs[1][3], fs5=fs[2][3], ps2=fs[1][1])
                r.update(scene=name, method=method, f1=f[0][3], f2=f[1][3], f5=f[2][3], p2=f[1][1],
                         spv=fig["wall"] / max(fig["views"], 1), cpv=fig.get("cpu", float("nan")) / max(fig["views"], 1),
                         mb=fig["maxrss_mb"], load=fig["load"])
                rows.append(r)
                _print_row(r)
    return rows


def issue_scale(root: Path) -> float:
    """How many of this scene's units make one metre of a 5-10 m scene (issue #12's stated regime).

    The renderer's street is ~45 units across (a storey ~3) and its room ~14; the issue's F targets are
    for scenes 5-10 m across. Rendered at 1:s, the same images would show a street of that extent, so
    its F at 1/2/5 cm equals this cloud's F at s x 1/2/5 units. Scenes already within 5-10: 1."""
    extent = json.loads((root / "gt" / "scene.json").read_text())["extent"]
    return float(extent / np.clip(extent, 5.0, 10.0))


def method_spec(spec: str) -> tuple[str, dict]:
    """'classic' or 'classic:planar=0,windows=[5,5,7]' -> (method, method options); values parse as JSON
    (a comma inside brackets belongs to a list, also nested: 'factors=[[1,2],[3,4]]')."""
    name, _, rest = spec.partition(":")
    parts, depth, start = [], 0, 0
    for i, c in enumerate(rest + ","):  # split at the commas outside every bracket
        depth += (c == "[") - (c == "]")
        if c == "," and depth == 0:
            parts.append(rest[start:i])
            start = i + 1
    if depth != 0:
        raise SystemExit(f"--methods {spec!r}: unbalanced brackets")
    opts = {}
    for kv in filter(None, parts):
        k, _, v = kv.partition("=")
        try:
            opts[k] = json.loads(v)
        except json.JSONDecodeError:
            raise SystemExit(f"--methods {spec!r}: {k}={v} is not NAME=JSON") from None
    return name, opts


def _resample(g: np.ndarray, shape) -> np.ndarray:
    from pipelines.evaluate.depth_metrics import _resample_nearest

    return _resample_nearest(g, *shape)


def real_rows(args, methods) -> list[dict]:
    rows = []
    sets = args.real.split(",")
    for poses in args.poses.split(","):
        for readout in args.rolling_shutter.split(","):
            rows += _real_rows(args, methods, sets, poses, readout)
    return rows


def _real_rows(args, methods, sets, poses, readout: str = "0") -> list[dict]:
    """The real sets with their given cameras (``poses`` "given") or with `--refine-poses` ("refined");
    a ``readout`` other than 0 imports them with `--rolling-shutter READOUT`."""
    rows = []
    imp, tag, label = {"given": ({}, "", ""), "refined": ({"refine_poses": True}, "-refined", " (refined)"),
                       "refined-k": ({"refine_poses": True, "refine_intrinsics": True}, "-refinedk", " (ref+K)")}[poses]
    if readout not in ("0", "0.0"):
        imp = {**imp, "rolling_shutter": readout if readout == "auto" else float(readout)}
        tag, label = tag + f"-rs{readout}", label + f" rs {readout}"
    dtu = SHARED / "dtu-scan24-masks"
    if dtu.is_dir() and "dtu" in sets:
        for method in methods:
            ws = Path(args.cache) / f"ws-dtu24masks{tag}-{method.replace('=', '')}"
            fig = run_chain(dtu, ws, *method_spec(method), imp=imp)
            r = mask_metrics(ws, dtu)
            r.update(scene=("dtu-scan24" + label) if label else "dtu-scan24-masks", method=method, spv=fig["wall"] / max(fig["views"], 1),
                     mb=fig["maxrss_mb"], load=fig["load"])
            rows.append(r)
            _print_row(r)
    holo = Path(args.holo_dir) if args.holo_dir else SHARED / "hololens-office-video"
    if holo.is_dir() and "hololens" in sets:
        for method in methods:
            ws = Path(args.cache) / f"ws-hololens{tag}-{method.replace('=', '')}"
            fig = run_chain(holo, ws, *method_spec(method), fuse=False, imp=imp)
            views = sorted(int(p.name[:8]) for p in (holo / "cams").glob("*_cam.txt"))

            def gt(v, shape):
                import cv2  # 16-bit PNG in millimetres: io.read_image would give 8-bit RGB

                g = cv2.imread(str(holo / "gt_depth" / f"{v:08d}.png"), cv2.IMREAD_UNCHANGED).astype(np.float64)
                return _resample(g / 1000.0, shape)

            r = pixel_metrics(ws, gt, views, conf_thresh(ws))
            r.update(scene=("hololens" + label) if label else "hololens-office-video", method=method, spv=fig["wall"] / max(fig["views"], 1),
                     mb=fig["maxrss_mb"], load=fig["load"])
            rows.append(r)
            _print_row(r)
            # How much is the data's: on 11 of the 20 frames the images disagree with the recorded poses
            # by 3-8 % of depth (bench_pose_photo.py), which no photometric depth can undo.
            for name, sub, scaled in (("frames 13-19 (images agree with poses)", range(13, 20), False),
                                      ("per-frame best scale (oracle)", views, True)):
                o = pixel_metrics(ws, gt, [v for v in views if v in sub], conf_thresh(ws), scaled)
                print(f"  {name:<40} confident {o['cover']:.3f}, median error {o['conf_med']:.2f} %, "
                      f"within 5 % {o['conf5']:.3f}", flush=True)
            r["world"] = world_metrics(ws, holo, gt, views, conf_thresh(ws))
            print("  in 3D, against the GT lifted through the recorded poses: " + "; ".join(
                f"{k} median {v['med']:.2f} %, within 1 % {v['w1']:.3f}" for k, v in r["world"].items()), flush=True)
            # the fused cloud too, with the default (parallax-aware) levels and the release's fixed ones
            for name, over in (("default", {}), ("release levels", {"dyn_depth_cap": 0.0})):
                f = fused_gt_metrics(ws, gt, views, **over)
                r[f"fused_{name}"] = f
                print(f"  fused ({name:<14}) {f['points']:>8} points, median error {f['med']:.2f} %, within 5 % "
                      f"{f['w5']:.3f}, GT pixels covered within 5 % {f['compl']:.3f}", flush=True)
    return rows


HEADER = (f"{'scene':<24}{'method':<15}{'F@1':>6}{'F@2':>6}{'F@5':>6}{'P@2':>6}{'px<1%':>7}{'med%':>7}"
          f"{'cover':>7}{'cmed%':>7}{'c<5%':>6}{'mPrec':>7}{'mPrcV':>6}{'mCov':>6}{'s/view':>7}{'cpu/v':>6}{'load':>6}{'MB':>6}")


def _print_row(r: dict) -> None:
    def g(k, fmt):
        v = r.get(k)
        return f"{v:{fmt}}" if v is not None and v == v else f"{'-':>{int(fmt.split('.')[0])}}"

    print(f"{r['scene']:<24}{r['method']:<15}{g('f1', '6.3f')}{g('f2', '6.3f')}{g('f5', '6.3f')}{g('p2', '6.3f')}"
          f"{g('px1', '7.3f')}{g('med', '7.3f')}{g('cover', '7.3f')}{g('conf_med', '7.2f')}{g('conf5', '6.3f')}"
          f"{g('mask_prec', '7.3f')}{g('mask_prec_seen', '6.3f')}{g('mask_cover', '6.3f')}{g('spv', '7.2f')}{g('cpv', '6.2f')}{g('load', '6.1f')}{g('mb', '6.0f')}",
          flush=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--kinds", default="object,street,room")
    ap.add_argument("--looks", default="plain,hard", help="synth looks (pipelines.synth.look.LOOKS)")
    ap.add_argument("--methods", default="classic,classic-sweep",
                    help="method specs, comma-separated, or ';'-separated when a spec has options "
                         "(method:key=json,...), e.g. 'classic;classic:planar=false;classic-sweep'")
    ap.add_argument("--seed", type=int, default=9100, help="first seed (held out from development)")
    ap.add_argument("--views", type=int, default=16)
    ap.add_argument("--size", type=int, nargs=2, default=(640, 480), metavar=("W", "H"))
    ap.add_argument("--no-real", action="store_true", help="skip the real sets")
    ap.add_argument("--no-synth", action="store_true", help="only the real sets")
    ap.add_argument("--real", default="dtu,hololens", help="which real sets: dtu, hololens or both")
    ap.add_argument("--poses", default="given", help="real sets' cameras, comma-separated (rows side by side): "
                    "given, refined (`gomvs import --refine-poses`), refined-k (and --refine-intrinsics)")
    ap.add_argument("--rolling-shutter", default="0", help="real sets imported with `--rolling-shutter R`, "
                    "comma-separated readouts (rows side by side): 0 (as recorded), 0.06, 0.1, auto")
    ap.add_argument("--holo-dir", help="another scene in the HoloLens set's layout (e.g. benchmarks/rs_correct.py's copy)")
    ap.add_argument("--cache", default="/tmp/bench_mvs")
    ap.add_argument("--json", help="also write the rows here")
    ap.add_argument("--workers", default="1", help="depth-stage worker processes (2 = both cores of this box, "
                    "one torch thread each)")
    ap.add_argument("--child", nargs=4, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        depth_child(*args.child)
        return
    global WORKERS
    WORKERS = args.workers
    methods = args.methods.split(";") if ";" in args.methods else args.methods.split(",")
    print(f"load average at start {os.getloadavg()[0]:.1f} (2-core machine shared with others)")
    print(HEADER)
    print("-" * len(HEADER))
    rows = ([] if args.no_synth else synth_rows(args, methods)) + ([] if args.no_real else real_rows(args, methods))
    print()
    print("summary: medians over scenes per method")
    for method in methods:
        sel = [r for r in rows if r["method"] == method and "f1" in r]
        if sel:
            med = {k: float(np.median([r[k] for r in sel])) for k in ("f1", "f2", "f5", "p2", "px1", "med", "cover", "spv")}
            worst = {k: min(r[k] for r in sel) for k in ("f1", "f2", "f5", "p2")}
            print(f"  {method:<15} F {med['f1']:.3f}/{med['f2']:.3f}/{med['f5']:.3f} (worst {worst['f1']:.3f}/"
                  f"{worst['f2']:.3f}/{worst['f5']:.3f}), P@2 {med['p2']:.3f} (worst {worst['p2']:.3f}), "
                  f"px<1% {med['px1']:.3f}, med {med['med']:.3f} %, cover {med['cover']:.3f}, {med['spv']:.2f} s/view")
    scaled = [r for r in rows if "scale" in r]
    if scaled:
        print("\nscenes larger than the issue's 5-10 m, F with thresholds x scale (the same images rendered at "
              "1:scale, i.e. in the issue's units)")
        for r in scaled:
            print(f"  {r['scene']:<22}{r['method']:<15} x{r['scale']:.2f}  F {r['fs1']:.3f}/{r['fs2']:.3f}/"
                  f"{r['fs5']:.3f}  P@2 {r['ps2']:.3f}")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
