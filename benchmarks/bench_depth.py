"""Depth benchmark of the training-free method on synthetic scenes with exact GT (issue #4).

Renders FRESH seeds (never the ones the method was developed on) of several scene kinds with
`pipelines.synth.render_scene`, runs `pipelines.depth.classic.estimate` per reference view with its
first N pair.txt sources, and prints per-view statistics over pixels with GT:

  med%     median |d - gt| / gt over confident pixels (confidence > the fusion threshold)
  <1%, <.5%  fraction of confident pixels within 1 % / 0.5 % of GT
  cover    confident pixels / GT pixels (completeness at the fusion threshold)
  slant<1% fraction of pixels on slanted planar faces (GT planar mask, normal > 30 deg from the
           viewing ray) within 1 % of GT, *without* a confidence threshold (GCP vs ablation)
  s/view   wall seconds and process CPU seconds; peak RSS of the process while it ran (MB)

The ablation row ("fp") is the same method with fronto-parallel aggregation (conf.gcp=False).
A textureless scene reports the fraction of textureless GT pixels above the threshold.

  python benchmarks/bench_depth.py                      # 3 kinds, 4 reference views each
  python benchmarks/bench_depth.py --kinds object --refs 2 --size 320 240   # quick look
  python benchmarks/bench_depth.py --fscore   # fused-cloud F-score at 0.01/0.02/0.05 vs OpenMVS/MVE
  python benchmarks/bench_depth.py --mem      # peak RSS vs number of source views
Timings are noisy on the shared 2-core box: the summary reports medians; CPU seconds are a
load-independent companion figure (1 thread by default, --threads to change).
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import threading
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from pipelines import io  # noqa: E402
from pipelines.depth.classic import ClassicConf, estimate  # noqa: E402


class PeakRSS:
    """Samples this process's resident set size every 10 ms while active (MB)."""

    def __enter__(self):
        self.peak = self._rss()
        self._stop = False
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()
        return self

    def _rss(self):
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20

    def _run(self):
        while not self._stop:
            self.peak = max(self.peak, self._rss())
            time.sleep(0.01)

    def __exit__(self, *exc):
        self._stop = True
        self._t.join()


def load_scene(root: Path):
    cams = {v: io.read_cam(p) for v,
            p in ((int(p.name[:8]), p) for p in sorted((root / "cams").glob("*_cam.txt")))}
    pairs = io.read_pair(root / "pair.txt")
    return cams, pairs


def load_view(root: Path, v: int):
    img = next((root / "images").glob(f"{v:08d}.*"))
    rgb = io.read_image(img).astype(np.float32) / 255.0
    gt = io.read_pfm(root / "gt" / "depth" / f"{v:08d}.pfm")
    extra = {}
    for name in ("planar", "textureless"):
        p = root / "gt" / name / f"{v:08d}.png"
        if p.exists():
            extra[name] = io.read_image(p)[..., 0] > 127
    n = root / "gt" / "normals" / f"{v:08d}.npy"
    if n.exists():
        extra["normal"] = io.read_normal(n)
    return rgb, gt, extra


def sample_for(root, cams, pairs, ref, n_src):
    src = [s for s, _ in pairs[ref]][:n_src]
    views = [ref] + src
    rgbs, gt, extra = [], None, None
    for i, v in enumerate(views):
        rgb, g, e = load_view(root, v)
        rgbs.append(rgb)
        if i == 0:
            gt, extra = g, e
    imgs = torch.from_numpy(np.stack(rgbs).transpose(0, 3, 1, 2).copy())
    E = torch.tensor(np.stack([cams[v].extrinsic for v in views]), dtype=torch.float32)
    K = torch.tensor(np.stack([cams[v].K for v in views]), dtype=torch.float32)
    return imgs, E, K, cams[ref].depth_range(), gt, extra


def slanted_mask(extra, K, min_deg=30.0):
    if "planar" not in extra or "normal" not in extra:
        return None
    n = extra["normal"]
    ray = io.pixel_rays(K, *n.shape[1:])
    ray = ray / np.linalg.norm(ray, axis=0, keepdims=True)
    cos = np.abs((n * ray).sum(0))
    return extra["planar"] & (cos < np.cos(np.deg2rad(min_deg)))


def evaluate(depth, conf, gt, thr, extra, slant):
    m = gt > 0
    if "textureless" in extra:
        m &= ~extra["textureless"]
    rel = np.abs(depth - gt) / np.where(gt > 0, gt, 1)
    sel = m & (conf > thr)
    r = {"med": np.median(rel[sel]) * 100 if sel.any() else np.nan,
         "in1": (rel[sel] < 0.01).mean() if sel.any() else np.nan,
         "in05": (rel[sel] < 0.005).mean() if sel.any() else np.nan,
         "cover": sel.sum() / max(m.sum(), 1),
         "all_in1": (rel[m] < 0.01).mean()}
    if slant is not None and (slant & m).sum() > 100:
        r["slant_in1"] = (rel[slant & m] < 0.01).mean()
        r["slant_med"] = np.median(rel[slant & m]) * 100
    if "textureless" in extra and extra["textureless"].any():
        t = extra["textureless"] & (gt > 0)
        r["flat_conf"] = (conf[t] > thr).mean()
    return r


def fscore(cloud: np.ndarray, scene_root: Path,
           taus=(0.01, 0.02, 0.05)) -> list[tuple[float, float, float, float]]:
    """(tau, precision, recall, F) per threshold: precision = fused points within tau of the GT mesh,
    recall = GT surface points seen by >= 2 views within tau of a fused point."""
    from pipelines.mesh.metrics import fscores

    mesh = io.read_ply(scene_root / "gt" / "mesh.ply")
    gt = io.read_ply(scene_root / "gt" / "points.ply")
    pts = gt["xyz"]
    if "n_views" in gt:
        pts = pts[np.asarray(gt["n_views"]) >= 2]
    return [(t, *f) for t, f in zip(taus, fscores(cloud, mesh["xyz"], mesh["faces"], pts, taus))]


def run_fscore(args):
    """Whole chain on a fresh 16-view object scene: gomvs import -> depth (classic) -> fuse -> F-score."""
    import subprocess

    from pipelines.synth import render_scene

    seed = args.seed + 200
    root = Path(args.cache) / f"object-s{seed}-{args.size[0]}x{args.size[1]}-v16"
    if not (root / "gt" / "scene.json").exists():
        render_scene(root, kind="object", views=16, size=tuple(args.size), seed=seed)
    ws = Path(args.cache) / f"ws-object-s{seed}"
    thr = ClassicConf(passes=1).fusion_thresh
    t0 = time.perf_counter()
    for cmd in (["import", str(root), "-w", str(ws)], ["depth", "-w", str(ws), "--method", "classic-sweep"],
                ["fuse", "-w", str(ws), "--conf-thresh", str(thr)]):
        subprocess.run([sys.executable, "-m", "gomvs_cli.main", "-q", *cmd], check=True, cwd=REPO)
    wall = time.perf_counter() - t0
    cloud = io.read_ply(ws / "fused.ply")["xyz"]
    print(f"\nF-score, fused cloud of object-s{seed} (16 views, {args.size[0]}x{args.size[1]}, "
          f"{len(cloud)} points, import+depth+fuse {wall:.0f} s wall = {wall / 16:.1f} s/view)")
    print(f"{'tau':>6}{'prec':>8}{'recall':>8}{'F':>8}{'OpenMVS F':>11}{'MVE F':>8}")
    ref = {0.01: (0.63, 0.70), 0.02: (0.68, 0.73), 0.05: (0.73, 0.77)}
    for t, p, r, f in fscore(cloud, root):
        print(f"{t:>6.2f}{p:>8.3f}{r:>8.3f}{f:>8.3f}{ref[t][0]:>11.2f}{ref[t][1]:>8.2f}")


def run_mem(args):
    """Peak RSS of one reference view against the number of source views (fresh process each)."""
    import subprocess

    root = Path(args.cache) / f"object-s{args.seed}-{args.size[0]}x{args.size[1]}-v{args.views}"
    if not (root / "gt" / "scene.json").exists():
        from pipelines.synth import render_scene

        render_scene(root, kind="object", views=args.views, size=tuple(args.size), seed=args.seed)
    code = ("import sys, resource, torch; sys.path.insert(0, {b!r}); from bench_depth import *; "
            "torch.set_num_threads(1); cams, pairs = load_scene(Path({r!r})); "
            "imgs, E, K, rng, gt, extra = sample_for(Path({r!r}), cams, pairs, 4, {n}); "
            "base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss; "
            "estimate(imgs, E, K, rng, ClassicConf()); "
            "print(base / 1024, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)")
    print(f"\npeak RSS of one {args.size[0]}x{args.size[1]} view vs source views (MB; the stage streams "
          "views, so a scene's view count does not add to it)")
    print(f"{'sources':>8}{'before':>9}{'peak':>9}{'delta':>9}")
    for n in (1, 2, 4, 8):
        out = subprocess.run([sys.executable, "-c",
                              code.format(b=str(REPO / "benchmarks"), r=str(root), n=n)],
                             capture_output=True, text=True, check=True, cwd=REPO).stdout.split()
        before, peak = float(out[-2]), float(out[-1])
        print(f"{n:>8}{before:>9.0f}{peak:>9.0f}{peak - before:>9.0f}")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--kinds", default="object,street,room", help="comma-separated synth scene kinds")
    ap.add_argument("--seed", type=int, default=4242,
                    help="first seed (fresh seeds: not used in development)")
    ap.add_argument("--views", type=int, default=16, help="views per rendered scene")
    ap.add_argument("--refs", type=int, default=4, help="reference views evaluated per scene (evenly spaced)")
    ap.add_argument("--src", type=int, default=4, help="source views per reference (pair.txt order)")
    ap.add_argument("--size", type=int, nargs=2, default=(640, 480), metavar=("W", "H"))
    ap.add_argument("--threads", type=int, default=1, help="torch threads")
    ap.add_argument("--no-ablation", action="store_true", help="skip the fronto-parallel ablation")
    ap.add_argument("--textureless", action="store_true", help="also run a textureless object scene")
    ap.add_argument("--cache", default="/tmp/bench_depth_scenes", help="where rendered scenes are kept")
    ap.add_argument("--fscore", action="store_true",
                    help="only the F-score of the fused cloud (import -> depth -> fuse) on a fresh "
                         "object scene")
    ap.add_argument("--mem", action="store_true", help="only peak memory vs number of source views")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if args.mem:
        run_mem(args)
        return
    if args.fscore:
        run_fscore(args)
        return
    from pipelines.synth import render_scene

    conf_gcp = ClassicConf()
    variants = [("gcp", conf_gcp)] + ([] if args.no_ablation else [("fp", ClassicConf(gcp=False))])
    thr = ClassicConf(passes=1).fusion_thresh
    jobs = [(k, args.seed + i, False) for i, k in enumerate(args.kinds.split(","))]
    if args.textureless:
        jobs.append(("object", args.seed + 100, True))
    rows = []
    hdr = (f"{'scene':<22}{'view':>5} {'var':<4}{'med%':>7}{'<1%':>7}{'<.5%':>7}{'cover':>7}{'slant<1%':>9}"
           f"{'flat>thr':>9}{'wall s':>8}{'cpu s':>7}{'MB':>6}")
    print(hdr)
    print("-" * len(hdr))
    for kind, seed, flat in jobs:
        name = f"{kind}-s{seed}" + ("-flat" if flat else "")
        root = Path(args.cache) / f"{name}-{args.size[0]}x{args.size[1]}-v{args.views}"
        if not (root / "gt" / "scene.json").exists():
            render_scene(root, kind=kind, views=args.views, size=tuple(args.size), seed=seed,
                         textureless=flat)
        cams, pairs = load_scene(root)
        ids = sorted(cams)
        refs = [ids[int(i)] for i in np.linspace(0, len(ids) - 1, args.refs, endpoint=False).round()]
        for ref in refs:
            imgs, E, K, rng, gt, extra = sample_for(root, cams, pairs, ref, args.src)
            slant = slanted_mask(extra, K[0].numpy())
            for vname, conf in variants:
                with PeakRSS() as mem:
                    t0, c0 = time.perf_counter(), time.process_time()
                    out = estimate(imgs, E, K, rng, conf)
                    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
                r = evaluate(out["depth"].numpy(), out["confidence"].numpy(), gt, thr, extra, slant)
                r.update(scene=name, view=ref, var=vname, wall=wall, cpu=cpu, mb=mem.peak, kind=kind,
                         flat=flat)
                rows.append(r)
                print(f"{name:<22}{ref:>5} "
                      f"{vname:<4}{r['med']:>7.3f}{r['in1']:>7.3f}{r['in05']:>7.3f}{r['cover']:>7.3f}"
                      f"{r.get('slant_in1', np.nan):>9.3f}{r.get('flat_conf', np.nan):>9.3f}{wall:>8.2f}"
                      f"{cpu:>7.2f}{mem.peak:>6.0f}",
                      flush=True)
    print()
    print(f"summary (medians over views; fusion threshold {thr})")
    print(f"{'group':<16}{'var':<5}{'med%':>7}{'<1%':>7}{'<.5%':>7}{'cover':>7}{'slant<1%':>9}"
          f"{'slant med%':>11}{'wall s':>8}{'cpu s':>7}")
    groups = sorted({(r["kind"] + ("-flat" if r["flat"] else ""), r["var"]) for r in rows})
    groups += [("ALL", v) for v, _ in variants]
    for g, v in groups:
        sel = [r for r in rows if r["var"] == v
               and (g == "ALL" and not r["flat"] or r["kind"] + ("-flat" if r["flat"] else "") == g)]
        if not sel:
            continue
        med = lambda k, sel=sel: np.nanmedian([r.get(k, np.nan) for r in sel])  # noqa: E731
        print(f"{g:<16}{v:<5}{med('med'):>7.3f}{med('in1'):>7.3f}{med('in05'):>7.3f}{med('cover'):>7.3f}"
              f"{med('slant_in1'):>9.3f}{med('slant_med'):>11.3f}{med('wall'):>8.2f}{med('cpu'):>7.2f}")
    flat_rows = [r for r in rows if "flat_conf" in r and r["var"] == "gcp"]
    if flat_rows:
        print("textureless pixels above threshold (gcp): median "
              f"{np.median([r['flat_conf'] for r in flat_rows]):.3f}")
    print(f"peak RSS {max(r['mb'] for r in rows):.0f} MB; torch threads {args.threads}; "
          f"load average {os.getloadavg()[0]:.1f}; maxrss "
          f"{resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB")


if __name__ == "__main__":
    main()
