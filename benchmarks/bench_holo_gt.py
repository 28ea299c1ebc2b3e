"""Where do a video's images disagree with its recorded poses and GT depth: the GT, the poses, or the clock?

bench_pose_photo.py finds, per frame, the factor s at which GT depth * s fits the frame's sources best
(HoloLens frames 1-3: 0.96-0.97, 5-12: 1.03-1.08). Three explanations predict different things:

  GT depth scaled per frame   the same s against every source of the frame, and the frames' GT maps
                              disagree with each other by |s_i - s_j| through the poses (gt<->gt);
  relative poses wrong        s differs between the sources of one frame (each pair has its own error);
  a clock offset (images taken tau frames from their recorded poses)
                              one tau for all frames makes every s ~1.00;
  GT misregistered in 2-D     (depth-to-colour extrinsics) a pixel shift of the GT map raises the
                              frame's photometric score;
  a rolling shutter           the top rows fit a pose a little earlier than the recorded one, the
                              bottom rows one a little later.

Printed (--parts): pairs: per frame, s against each neighbour alone (r-2, r-1, r+1, r+2); clock: the
score of the GT depth with every pose moved tau frames along the recorded path (mean ZNCC, per-frame
best s); depth: s on the nearest and the farthest third of each frame's GT pixels; rows: per band of
rows the tau that fits it best; shift: the best 2-D shift of each GT map (pixels, with the score gain).

    python benchmarks/bench_holo_gt.py ../shared/data/hololens-office-video   (~20 min at load 12, 1 thread)
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np
import torch
from bench_pose_photo import load_scene  # benchmarks/, beside this file

from pipelines import log
from pipelines.depth.classic import cost as C

SCALES = torch.linspace(0.90, 1.10, 21)  # 1 % steps


def shifted_pose(E: list[np.ndarray], v: int, tau: float) -> np.ndarray:
    """World->camera of frame v moved tau frames along the recorded path (linear in the
    camera centre, geodesic in the rotation, between v and its neighbour on tau's side)."""
    if tau == 0:
        return E[v]
    j = v + 1 if tau > 0 else v - 1
    if not 0 <= j < len(E):  # extrapolate from the other side
        j, tau = (v - 1, -tau) if tau > 0 else (v + 1, -tau)
    a = abs(tau)
    Ca, Cb = np.linalg.inv(E[v]), np.linalg.inv(E[j])  # camera->world
    rv, _ = cv2.Rodrigues(Ca[:3, :3].T @ Cb[:3, :3])
    Rt, _ = cv2.Rodrigues(rv * a)
    out = np.eye(4)
    out[:3, :3] = Ca[:3, :3] @ Rt
    out[:3, 3] = (1 - a) * Ca[:3, 3] + a * Cb[:3, 3]
    return np.linalg.inv(out)


def scores(gray, K, E, r: int, srcs: list[int], g: torch.Tensor, k: int, scales=SCALES,
           m: torch.Tensor | None = None) -> torch.Tensor:
    """Mean over GT pixels (or the pixels m) of the best-k ZNCC of GT depth * s, per s in scales."""
    m = g > 0 if m is None else m & (g > 0)
    hyp = scales.view(-1, 1, 1) * torch.where(m, g, torch.ones_like(g))
    Er = torch.from_numpy(E[r].astype(np.float32))
    Es = torch.stack([torch.from_numpy(E[s].astype(np.float32)) for s in srcs])
    warped, valid = C.warp_sources(gray[srcs], K, Er, K.expand(len(srcs), 3, 3), Es, hyp)
    sim = C.zncc_volume(gray[r:r + 1], warped, valid, 5, 1e-4)
    return C.best_k_mean(sim, k)[:, m].mean(1)


def neighbours(r: int, n: int) -> list[int]:
    return [r + d for d in (-2, -1, 1, 2) if 0 <= r + d < n]


def s_of(sc: torch.Tensor) -> float:
    return float(SCALES[int(sc.argmax())])


def pairs_table(gray, K, E, gt, n) -> None:
    print("best GT scale against each neighbour alone (k=1), and against the four (best 2):")
    print(f"{'frame':>5} {'r-2':>6} {'r-1':>6} {'r+1':>6} {'r+2':>6} {'all':>6}")
    for r in range(n):
        cols = [f"{s_of(scores(gray, K, E, r, [r + d], gt[r], 1)):>6.3f}" if 0 <= r + d < n else f"{'-':>6}"
                for d in (-2, -1, 1, 2)]
        print(f"{r:>5} " + " ".join(cols) + f" {s_of(scores(gray, K, E, r, neighbours(r, n), gt[r], 2)):>6.3f}",
              flush=True)


def clock_table(gray, K, E, gt, n, taus) -> None:
    print("\nevery pose moved tau frames along the recorded path (GT maps as they are):")
    print(f"{'tau':>5} {'zncc@1':>7} {'med |s-1|':>9} {'frames |s-1|<=1%':>17}  per-frame s")
    for tau in taus:
        Et = [shifted_pose(E, v, tau) for v in range(n)]
        z1, ss = [], []
        for r in range(n):
            sc = scores(gray, K, Et, r, neighbours(r, n), gt[r], 2)
            z1.append(float(sc[10]))
            ss.append(s_of(sc))
        dev = np.abs(np.array(ss) - 1)
        print(f"{tau:>5.2f} {np.mean(z1):>7.3f} {100 * np.median(dev):>8.2f}% {int((dev <= 0.01).sum()):>11}/{n}  "
              + " ".join(f"{s:.3f}" for s in ss), flush=True)


def depth_table(gray, K, E, gt, n) -> None:
    print("\nbest GT scale on the frame's nearest and farthest third of GT pixels (four sources, best 2):")
    print("  a depth or baseline scale error gives one s at every depth; a rotation (or clock) error")
    print("  shifts every pixel alike, i.e. 1/s - 1 grows with depth")
    print(f"{'frame':>5} {'near z':>7} {'s':>6} {'far z':>7} {'s':>6}")
    for r in range(n):
        z = gt[r][gt[r] > 0]
        lo, hi = float(z.quantile(1 / 3)), float(z.quantile(2 / 3))
        sn = s_of(scores(gray, K, E, r, neighbours(r, n), gt[r], 2, m=gt[r] <= lo))
        sf = s_of(scores(gray, K, E, r, neighbours(r, n), gt[r], 2, m=gt[r] >= hi))
        print(f"{r:>5} {float(z[z <= lo].median()):>6.2f}m {sn:>6.3f} {float(z[z >= hi].median()):>6.2f}m {sf:>6.3f}",
              flush=True)


def rows_table(gray, K, E, gt, n, taus) -> None:
    """Rolling shutter: the image's rows are read out one after another, so on a turning camera each
    band of rows has its own pose. Per band, the clock offset whose poses fit it best (GT depth)."""
    h = gt[0].shape[0]
    bands = [(0, h // 3), (h // 3, 2 * h // 3), (2 * h // 3, h)]
    one = torch.ones(1)
    print("\nper band of image rows (top / middle / bottom third), the clock offset tau (frames) whose")
    print("poses fit it best at GT depth; a rolling shutter reads the bands at different times:")
    print(f"{'frame':>5} {'top':>6} {'mid':>6} {'bottom':>6}  zncc at tau 0 -> best (per band)")
    spans = []
    for r in range(n):
        row = torch.arange(h).view(-1, 1).expand_as(gt[r])
        best, at0 = [], []
        for a, b in bands:
            m = (row >= a) & (row < b)
            sc = torch.stack([scores(gray, K, [shifted_pose(E, v, t) for v in range(n)], r, neighbours(r, n),
                                     gt[r], 2, one, m)[0] for t in taus])
            best.append(taus[int(sc.argmax())])
            at0.append(f"{float(sc[taus.index(0.0)]):.3f}->{float(sc.max()):.3f}")
        spans.append(best[2] - best[0])
        print(f"{r:>5} " + " ".join(f"{t:>6.2f}" for t in best) + "  " + " ".join(at0), flush=True)
    print(f"median bottom - top: {np.median(spans):.3f} frames")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("scene", type=Path)
    ap.add_argument("--taus", default="-0.5,-0.25,0,0.25,0.5", help="clock offsets of the clock table (frames)")
    ap.add_argument("--row-taus", default="-0.12,-0.09,-0.06,-0.03,0,0.03,0.06,0.09,0.12",
                    help="clock offsets of the rows table (frames)")
    ap.add_argument("--parts", default="pairs,clock,depth,rows,shift", help="which tables to print")
    args = ap.parse_args()
    log.setup(quiet=True)
    torch.set_num_threads(1)
    cams, imgs, _, gt = load_scene(args.scene)
    n, gt = len(cams), [torch.from_numpy(g) for g in gt]
    gray = C.to_gray(torch.stack([torch.from_numpy(im).permute(2, 0, 1).float() / 255 for im in imgs]))
    K = torch.from_numpy(np.asarray(cams[0].K, np.float32))  # one camera (the set's K is shared)
    E = [c.extrinsic for c in cams]
    parts = args.parts.split(",")
    if "pairs" in parts:
        pairs_table(gray, K, E, gt, n)
    if "clock" in parts:
        clock_table(gray, K, E, gt, n, [float(t) for t in args.taus.split(",")])
    if "depth" in parts:
        depth_table(gray, K, E, gt, n)
    if "rows" in parts:
        rows_table(gray, K, E, gt, n, [float(t) for t in args.row_taus.split(",")])
    if "shift" in parts:
        shift_table(gray, K, E, gt, n)


def shift_table(gray, K, E, gt, n) -> None:
    print("\n2-D shift of each GT map that fits its sources best (pixels; score at scale 1):")
    print(f"{'frame':>5} {'dx':>4} {'dy':>4} {'zncc@0':>7} {'zncc@best':>9}")
    for r in range(n):
        best, at0 = (-2.0, 0, 0), None
        for dy in range(-4, 5, 2):
            for dx in range(-4, 5, 2):
                g = torch.roll(gt[r], (dy, dx), (0, 1))
                sc = float(scores(gray, K, E, r, neighbours(r, n), g, 2, torch.ones(1))[0])
                at0 = sc if dx == dy == 0 else at0
                best = max(best, (sc, dx, dy))
        print(f"{r:>5} {best[1]:>4} {best[2]:>4} {at0:>7.3f} {best[0]:>9.3f}", flush=True)


if __name__ == "__main__":
    main()
