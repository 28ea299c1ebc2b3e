"""CPU seconds of the training-free method on one view, its C kernels against the torch paths, in one run.

The C kernels (pipelines/depth/classic/*.c: windowed ZNCC and best-k mean, GCP aggregation, pass 2's
round trips, PatchMatch's window cost) replace torch code with the same figures to float rounding;
``GOMVS_NATIVE=0`` runs the torch paths. A fresh object scene is rendered (default 640x480, the
issue's size); pass 1 runs on the reference and its 4 sources (C path) to give pass 2 its inputs,
then rounds interleave the two paths on the reference: pass 1, and pass 2 on the same pass-1 maps.
Printed: median CPU seconds per pass and path, the ratio, the load average, the share of GT pixels
within 1 % and confident on each path, and how far the two paths' depth maps are apart (a 1-ulp
difference in a cost can flip a near-tie between two hypotheses, so a few pixels move).

  python benchmarks/bench_classic_native.py                    # 640x480, 3 rounds
  python benchmarks/bench_classic_native.py --size 320 240 --rounds 5
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

from bench_depth import sample_for  # noqa: E402

from pipelines import io  # noqa: E402
from pipelines.depth.classic import ClassicConf, mvs, native  # noqa: E402


def _path(flag: str) -> None:
    os.environ["GOMVS_NATIVE"] = flag
    native.reset()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", type=int, nargs=2, default=(640, 480), metavar=("W", "H"))
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--seed", type=int, default=9600)
    ap.add_argument("--cache", default="/tmp/gomvs_bench_native")
    args = ap.parse_args()
    torch.set_num_threads(1)  # as the method runs (ClassicConf.threads)
    from pipelines.synth import render_scene

    root = Path(args.cache) / f"object-s{args.seed}-{args.size[0]}x{args.size[1]}"
    if not (root / "gt" / "scene.json").exists():
        render_scene(root, kind="object", views=8, size=tuple(args.size), seed=args.seed)
    cams = {int(p.name[:8]): io.read_cam(p) for p in (root / "cams").glob("*_cam.txt")}
    pairs = io.read_pair(root / "pair.txt")
    conf = ClassicConf()

    def sample(v):
        imgs, E, K, dr, gt, _ = sample_for(root, cams, pairs, v, 4)
        return {"imgs": imgs, "extrinsics": E, "intrinsics": K, "depth_range": dr}, torch.from_numpy(gt)

    _path("1")
    if None in (native.lib(), native.zncc_lib(), native.geo_lib(), native.gcp_lib()):
        sys.exit("bench_classic_native: the C kernels did not build here (no compiler?); nothing to compare")
    ref = 0
    s0, gt = sample(ref)
    views = [ref] + [s for s, _ in pairs[ref]][:4]
    depth1 = {v: mvs.predict(sample(v)[0], conf)["depth"] for v in views}
    srcs = [depth1[v] for v in views[1:]]
    times = {(p, k): [] for p in ("C", "torch") for k in ("pass 1", "pass 2")}
    outs = {}
    for _ in range(args.rounds):
        for name, flag in (("C", "1"), ("torch", "0")):
            _path(flag)
            t0 = time.process_time()
            p1 = mvs.predict(s0, conf)
            t1 = time.process_time()
            p2 = mvs.refine(s0, depth1[ref], srcs, conf)
            t2 = time.process_time()
            times[name, "pass 1"].append(t1 - t0)
            times[name, "pass 2"].append(t2 - t1)
            outs[name] = (p1, p2)
    os.environ.pop("GOMVS_NATIVE")
    native.reset()
    med = {k: float(np.median(v)) for k, v in times.items()}
    H, W = gt.shape
    print(f"training-free method, one view {W}x{H}, 4 sources, one thread, median of {args.rounds} rounds, "
          f"load {os.getloadavg()[0]:.1f}")
    m = gt > 0
    for i, key in enumerate(("pass 1", "pass 2")):
        print(f"  {key}: C {med['C', key]:.2f} CPU-s, torch {med['torch', key]:.2f} CPU-s, "
              f"torch / C = {med['torch', key] / med['C', key]:.2f}x")
        for name in ("C", "torch"):
            o = outs[name][i]
            err = ((o["depth"] - gt).abs() / gt.clamp(min=1e-6))[m]
            thr = 0.3 if i == 0 else conf.fusion_thresh
            print(f"    {name:6s} GT pixels within 1 %: {float((err < 0.01).float().mean()):.4f}, "
                  f"confident: {float((o['confidence'][m] > thr).float().mean()):.4f}")
        a, b = outs["C"][i]["depth"], outs["torch"][i]["depth"]
        rel = ((a - b).abs() / b.clamp(min=1e-6))[m]
        print(f"    depth C vs torch: max {float(rel.max()):.2e} relative, "
              f"{float((rel > 1e-5).float().mean()):.5f} of the pixels apart by more than 1e-5")
    tc = med["C", "pass 1"] + med["C", "pass 2"]
    tt = med["torch", "pass 1"] + med["torch", "pass 2"]
    print(f"  both passes: C {tc:.2f} CPU-s, torch {tt:.2f} CPU-s, torch / C = {tt / tc:.2f}x")


if __name__ == "__main__":
    main()
