"""CPU seconds of the PatchMatch refinement (pipelines/depth/classic/patchmatch.py), C window cost
against the torch path, in one run.

A fresh object scene is rendered at the given size; the refinement runs on one reference view with
4 sources at the resolution pass 2 gives it (1/4 of 640x480 = 160x120 by default), started from
the GT depth with 1 % noise in 8x8 blocks and fronto-parallel normals. Rounds interleave the two
paths; medians are printed with the load average (the machine is shared), the ratio, and how
many pixels the two end on within 1e-4 of each other (near ties may flip a few).

  python benchmarks/bench_patchmatch.py                       # 160x120, 5 rounds
  python benchmarks/bench_patchmatch.py --size 320 240 --rounds 3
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
from pipelines.depth.classic import ClassicConf, native  # noqa: E402
from pipelines.depth.classic import cost as C  # noqa: E402
from pipelines.depth.classic import patchmatch as PM  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", type=int, nargs=2, default=(160, 120), metavar=("W", "H"))
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--seed", type=int, default=9500)
    ap.add_argument("--cache", default="/tmp/gomvs_bench_pm")
    args = ap.parse_args()
    torch.set_num_threads(1)
    from pipelines.synth import render_scene

    root = Path(args.cache) / f"object-s{args.seed}-{args.size[0]}x{args.size[1]}"
    if not (root / "gt" / "scene.json").exists():
        render_scene(root, kind="object", views=8, size=tuple(args.size), seed=args.seed)
    cams = {int(p.name[:8]): io.read_cam(p) for p in (root / "cams").glob("*_cam.txt")}
    imgs, E, K, _, gt, _ = sample_for(root, cams, io.read_pair(root / "pair.txt"), 0, 4)
    gt = torch.from_numpy(gt)
    H, W = gt.shape
    gen = torch.Generator().manual_seed(0)
    blk = 1 + 0.01 * (torch.rand(H // 8 + 1, W // 8 + 1, generator=gen) * 2 - 1)
    start = gt * blk.repeat_interleave(8, 0).repeat_interleave(8, 1)[:H, :W]
    nrm = torch.zeros(3, H, W)
    nrm[2] = -1
    gray, conf = C.to_gray(imgs.float()), ClassicConf()
    if native.lib() is None:
        sys.exit("bench_patchmatch: the C kernel did not build here (no compiler?); nothing to compare")
    times: dict[str, list[float]] = {"C": [], "torch": []}
    outs = {}
    for _ in range(args.rounds):
        for name, flag in (("C", "1"), ("torch", "0")):
            os.environ["GOMVS_NATIVE"] = flag
            native.reset()
            t0 = time.process_time()
            outs[name] = PM.refine(gray, K, E, start, nrm, conf)["depth"]
            times[name].append(time.process_time() - t0)
    os.environ.pop("GOMVS_NATIVE")
    native.reset()
    med = {k: float(np.median(v)) for k, v in times.items()}
    same = float(((outs["C"] - outs["torch"]).abs() / gt.clamp(min=1e-6) < 1e-4)[gt > 0].float().mean())
    rel = lambda d: ((d - gt).abs() / gt)[gt > 0]  # noqa: E731
    print(f"PatchMatch refine, {W}x{H}, 4 sources, {conf.pm_iters} iteration(s), one thread, "
          f"median of {args.rounds} rounds, load {os.getloadavg()[0]:.1f}")
    for k in ("C", "torch"):
        r = rel(outs[k])
        print(f"  {k:6s} {med[k]:6.3f} CPU-s   within 1 %: {float((r < 0.01).float().mean()):.3f}   "
              f"median error {float(r.median()) * 100:.3f} %")
    print(f"  torch / C = {med['torch'] / med['C']:.2f}x; same depth (1e-4) on {same:.4f} of the pixels")


if __name__ == "__main__":
    main()
