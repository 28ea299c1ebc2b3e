"""Depth quality of a trained checkpoint vs the training-free method, on fresh synthetic scenes.

    python benchmarks/bench_train.py --weights runs/synth/last.ckpt            # gomvs vs classic
    python benchmarks/bench_train.py --weights W --scenes 6 --size 320x256 --normals gt
    python benchmarks/bench_train.py --classic-only                              # the baseline alone

Each scene is rendered with exact GT (``pipelines.synth.render_scene``, seeds 2,000,000,000 + i: never a
training or validation scene of `gomvs train`), imported into a workspace (`gomvs import`) and run
through the depth stage (`gomvs depth`) once per method, with the same views, sizes and normals.
Metrics over GT-valid pixels of the reference views: median relative error |d - gt| / gt, and the
fraction within 1 % / 5 % (a pixel with no estimate counts as a miss). Prints one row per (scene,
method) and a mean row per method; ``--json`` writes them.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from pipelines import io, log
from pipelines.cameras.import_scene import ImportConf
from pipelines.cameras.import_scene import run as import_run
from pipelines.depth import DepthConf
from pipelines.depth import run as depth_run
from pipelines.synth import KINDS, render_scene
from pipelines.workspace import Workspace

SEED0 = 2_000_000_000  # far from every seed `gomvs train` draws (seed * 1,000,003 + i)


def score(pred: np.ndarray, gt: np.ndarray) -> dict:
    valid = gt > 0
    rel = np.where(pred[valid] > 0, np.abs(pred[valid] - gt[valid]) / gt[valid], np.inf)
    return {"rel_median": float(np.median(rel)), "within_1pct": float((rel < 0.01).mean()),
            "within_5pct": float((rel < 0.05).mean()), "coverage": float((pred[valid] > 0).mean())}


def trained_settings(weights: str) -> dict:
    """The hypothesis counts / ratios a `gomvs train` checkpoint was trained with (official defaults else)."""
    import torch

    cfg = torch.load(weights, map_location="cpu", weights_only=True).get("config") or {}
    return {"ndepths": tuple(cfg.get("ndepths", (48, 32, 8))),
            "interval_ratios": tuple(cfg.get("interval_ratios", (4.0, 1.0, 0.5)))}


def run_method(scene: Path, work: Path, method: str, weights: str | None, views: list[int], args) -> dict:
    ws = Workspace(work)
    if not (work / "images").is_dir():
        import_run(ws, ImportConf(scene=scene))
    if args.normals == "gt":
        (work / "normals").mkdir(exist_ok=True)
        for v in views:
            shutil.copy(scene / "gt" / "normals" / f"{v:08d}.npy", work / "normals" / f"{v:08d}.npy")
    t = time.perf_counter()
    extra = trained_settings(weights) if (method == "gomvs" and not args.official_settings) else {}
    depth_run(ws, DepthConf(method=method, weights=weights, views=views, num_views=args.views,
                            max_size=args.size, device=args.device, precision=args.precision, **extra),
              force=True)
    seconds = time.perf_counter() - t
    rows = []
    for v in views:
        pred = io.read_pfm(work / "depth" / f"{v:08d}.pfm")
        gt = io.read_pfm(scene / "gt" / "depth" / f"{v:08d}.pfm")
        if pred.shape != gt.shape:
            import cv2
            pred = cv2.resize(pred, gt.shape[::-1], interpolation=cv2.INTER_NEAREST)
        rows.append(score(pred, gt))
    out = {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}
    out["seconds_per_view"] = seconds / len(views)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--weights", help="checkpoint to score (gomvs method)")
    ap.add_argument("--classic-only", action="store_true", help="score only the training-free method")
    ap.add_argument("--no-classic", action="store_true", help="score only the checkpoint")
    ap.add_argument("--scenes", type=int, default=3, help="fresh scenes (kinds cycle object/street/room)")
    ap.add_argument("--size", default="320x256", help="render and network size WxH")
    ap.add_argument("--views", type=int, default=5, help="views per depth sample")
    ap.add_argument("--scene-views", type=int, default=8, help="views rendered per scene")
    ap.add_argument("--refs", type=int, default=2, help="reference views scored per scene")
    ap.add_argument("--normals", choices=["none", "gt"], default="none",
                    help="none: each method's fallback (normals of the coarser depth); gt: exact normals")
    ap.add_argument("--official-settings", action="store_true",
                    help="run the checkpoint with 48/32/8 hypotheses, ratios 4/1/0.5 instead of its "
                         "training ones")
    ap.add_argument("--threads", type=int, default=0, help="torch CPU threads (0 = default; 1 on a busy CPU)")
    ap.add_argument("--device", default="auto")
    ap.add_argument("--precision", default="fp32")
    ap.add_argument("--keep", type=Path, help="keep scenes and workspaces here (default: a temp folder)")
    ap.add_argument("--json", type=Path, help="write the rows as JSON")
    args = ap.parse_args(argv)
    args.size = tuple(int(v) for v in args.size.lower().split("x"))
    log.setup(quiet=True)
    if args.threads > 0:
        import torch

        torch.set_num_threads(args.threads)
    methods = []
    if not args.no_classic:
        methods.append(("classic", None))
    if args.weights and not args.classic_only:
        methods.append(("gomvs", args.weights))
    if not methods:
        ap.error("nothing to score: give --weights and/or drop --no-classic")
    root = args.keep or Path(tempfile.mkdtemp(prefix="bench_train_"))
    rows = []
    print(f"{'scene':<22} {'method':<8} {'rel_median':>10} {'<1%':>7} {'<5%':>7} {'cover':>7} {'s/view':>7}")
    for i in range(args.scenes):
        kind, seed = KINDS[i % len(KINDS)], SEED0 + i
        scene = root / f"{kind}_{seed}"
        if not (scene / "gt" / "scene.json").exists():
            render_scene(scene, kind, views=args.scene_views, size=args.size, seed=seed, points=20_000)
        step = max(1, args.scene_views // (args.refs + 1))
        views = [step * (k + 1) for k in range(args.refs)]
        for method, weights in methods:
            try:
                r = run_method(scene, root / f"ws_{kind}_{seed}_{method}", method, weights, views, args)
            except Exception as e:  # one broken method must not hide the other's numbers
                print(f"{kind}/{seed:<15} {method:<8} FAILED: {e.__class__.__name__}: {str(e)[:150]}",
                      flush=True)
                continue
            r.update(scene=f"{kind}/{seed}", method=method)
            rows.append(r)
            print(f"{r['scene']:<22} {method:<8} {r['rel_median']:>10.4f} {r['within_1pct']:>7.1%} "
                  f"{r['within_5pct']:>7.1%} {r['coverage']:>7.1%} {r['seconds_per_view']:>7.1f}", flush=True)
    for method, _ in methods:
        m = [r for r in rows if r["method"] == method]
        if not m:
            continue
        print(f"{'MEAN':<22} {method:<8} {np.mean([r['rel_median'] for r in m]):>10.4f} "
              f"{np.mean([r['within_1pct'] for r in m]):>7.1%} "
              f"{np.mean([r['within_5pct'] for r in m]):>7.1%} {np.mean([r['coverage'] for r in m]):>7.1%} "
              f"{np.mean([r['seconds_per_view'] for r in m]):>7.1f}")
    if args.json:
        args.json.write_text(json.dumps({"args": {k: str(v) for k, v in vars(args).items()}, "rows": rows},
                                        indent=2))
    if not args.keep:
        shutil.rmtree(root, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
