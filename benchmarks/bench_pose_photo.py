"""Do a real set's images agree with its recorded poses and GT depth? A bound for any photometric depth.

For a scene with per-frame GT depth (`gt_depth/XXXXXXXX.png`, 16-bit millimetres, as
../shared/data/hololens-office-video) and cams in MVSNet layout, per frame:

  gt<->gt    median |relative difference| between the frame's GT depth carried into its neighbour
             frames (recorded poses) and their own GT depth: how well poses and GT depth agree;
  scale      the factor s (0.90-1.10, 1 % steps) at which GT depth * s matches the frame's sources
             best photometrically (5x5 ZNCC, mean of the best two of the four sources `gomvs import`
             picks, mean over the GT pixels); 1.00 when the images agree with poses and GT depth.

A frame whose best scale is s != 1 has its photometrically consistent depth |s - 1| away from GT,
whatever the matcher: on HoloLens frames 1-3 and 5-12 it is 3-8 %, which bounds the median-error
and within-5 % figures of bench_mvs.py --real hololens.

    python benchmarks/bench_pose_photo.py ../shared/data/hololens-office-video   (~1 min, 1 thread)
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import cv2
import numpy as np
import torch

from pipelines import io, log
from pipelines.cameras import import_scene
from pipelines.depth.classic import cost as C
from pipelines.workspace import Workspace


def gt_agreement(gt: list[np.ndarray], cams: list, i: int, j: int) -> float:
    """Median |d_j - z| / z of frame i's GT points seen in frame j (z their depth in j)."""
    ys, xs = np.nonzero(gt[i] > 0)
    z = gt[i][ys, xs]
    pc = (np.linalg.inv(cams[i].K) @ np.stack([xs, ys, np.ones_like(xs)])) * z
    X = np.linalg.inv(cams[i].extrinsic) @ np.vstack([pc, np.ones_like(z)])
    q = (cams[j].extrinsic @ X)[:3]
    uv = cams[j].K @ q
    u, v = np.round(uv[0] / uv[2]).astype(int), np.round(uv[1] / uv[2]).astype(int)
    h, w = gt[j].shape
    ok = (q[2] > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    dj, zq = gt[j][v[ok], u[ok]], q[2][ok]
    r = np.abs(dj[dj > 0] - zq[dj > 0]) / zq[dj > 0]
    return float(np.median(r[r < 0.2]))  # occlusions (> 20 %) left out


def load_scene(scene: Path) -> tuple[list, list[np.ndarray], dict, list[np.ndarray]]:
    """The HoloLens layout as `gomvs import` reads it (a temporary workspace; SCENE is only read): cams,
    images [H,W,3] uint8, pair.txt's sources, and the sensor's GT depth [H,W] float32 in metres."""
    with tempfile.TemporaryDirectory() as tmp:
        ws = Workspace(Path(tmp) / "ws")
        import_scene.run(ws, import_scene.ImportConf(scene=scene))
        n = len(list((scene / "cams").glob("*_cam.txt")))
        cams = [ws.camera(v) for v in range(n)]
        imgs = [io.read_image(ws.image_path(v)) for v in range(n)]
        pairs = ws.pairs()
    gt = [cv2.imread(str(scene / "gt_depth" / f"{v:08d}.png"), cv2.IMREAD_UNCHANGED).astype(np.float32) / 1000
          for v in range(n)]
    return cams, imgs, pairs, gt


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("scene", type=Path)
    args = ap.parse_args()
    log.setup(quiet=True)
    torch.set_num_threads(1)
    cams, imgs, pairs, gt = load_scene(args.scene)
    n = len(cams)
    scales = torch.linspace(0.90, 1.10, 21)
    print(f"{'frame':>5} {'gt<->gt':>8} {'scale':>6} {'zncc@1':>7} {'zncc@s':>7}")
    for r in range(n):
        nb = [j for j in (r - 1, r + 1) if 0 <= j < n]
        agree = np.mean([gt_agreement(gt, cams, r, j) for j in nb])
        vs = [r] + [s for s, _ in pairs[r][:4]]
        gray = C.to_gray(torch.stack([torch.from_numpy(imgs[v]).permute(2, 0, 1).float() / 255 for v in vs]))
        K = torch.stack([torch.from_numpy(np.asarray(cams[v].K, np.float32)) for v in vs])
        E = torch.stack([torch.from_numpy(cams[v].extrinsic.astype(np.float32)) for v in vs])
        g = torch.from_numpy(gt[r])
        m = g > 0
        hyp = scales.view(-1, 1, 1) * torch.where(m, g, torch.ones_like(g))
        warped, valid = C.warp_sources(gray[1:], K[0], E[0], K[1:], E[1:], hyp)
        score = C.best_k_mean(C.zncc_volume(gray[:1], warped, valid, 5, 1e-4), 2)[:, m].mean(1)
        best = int(score.argmax())
        print(f"{r:>5} {100 * agree:>7.2f}% {float(scales[best]):>6.2f} {float(score[10]):>7.3f} {float(score[best]):>7.3f}")


if __name__ == "__main__":
    main()
