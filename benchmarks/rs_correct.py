"""Undo a rolling shutter's rotation in a video scene's frames: a copy of the scene, images corrected.

A rolling shutter reads the rows one after another, so on a turning camera row y sees the world from
the pose at time t_y = readout * (y / H - 1/2) (in units of the step between recorded frames), not
from the recorded (middle-row) pose. On the HoloLens video (3-11 deg of turn per frame, 4-10 cm of
travel) the turn dominates: at the rows' ends +-readout/2 of a frame's turn is 1-3 px at f = 495,
as large as the parallax the depth is read from. Per frame the angular velocity comes from the
neighbouring recorded poses (central difference), and each output pixel takes the raw pixel that
row's rotated camera saw (rotation only: the travel within a readout is well under a pixel there).

    python benchmarks/rs_correct.py ../shared/data/hololens-office-video /tmp/holo-rs --readout 0.06

The copy keeps cams/, gt_depth/ and names.json as they are; nothing in SCENE is written.
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

import cv2
import numpy as np

from pipelines import io


def angular_velocity(E: list[np.ndarray], v: int) -> np.ndarray:
    """Rotation vector per frame step of view v in its camera frame: R(t) = exp([w] t) R_v."""
    steps = []
    for a, b in ((v - 1, v), (v, v + 1)):
        if 0 <= a and b < len(E):
            rv, _ = cv2.Rodrigues(E[b][:3, :3] @ E[a][:3, :3].T)
            steps.append(rv.ravel())
    return np.mean(steps, 0)


def correct(img: np.ndarray, K: np.ndarray, w: np.ndarray, readout: float) -> np.ndarray:
    """The global-shutter image at the recorded pose: out(u) = raw(K exp([w] t_y) K^-1 u), t_y from
    the raw row (two fixed-point steps from the output row)."""
    h, wd = img.shape[:2]
    ys, xs = np.mgrid[0:h, 0:wd].astype(np.float64)
    rays = np.linalg.inv(K) @ np.stack([xs.ravel(), ys.ravel(), np.ones(h * wd)])
    yraw = ys.ravel()
    for _ in range(2):
        t = readout * (yraw / h - 0.5)
        # small angles: exp([w] t) p ~ p + t w x p (w t is under 0.5 deg here)
        q = rays + t * np.cross(w, rays.T).T
        uv = K @ q
        xraw, yraw = uv[0] / uv[2], uv[1] / uv[2]
    mx, my = xraw.reshape(h, wd).astype(np.float32), yraw.reshape(h, wd).astype(np.float32)
    return cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("scene", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--readout", type=float, default=0.06, help="top-to-bottom readout, in frame steps")
    args = ap.parse_args()
    if args.out.resolve() == args.scene.resolve():
        raise SystemExit("rs_correct: OUT must not be the scene itself")
    shutil.copytree(args.scene, args.out, ignore=shutil.ignore_patterns("images"))
    (args.out / "images").mkdir()
    cams = sorted((args.scene / "cams").glob("*_cam.txt"))
    E = [io.read_cam(c).extrinsic for c in cams]
    for v, c in enumerate(cams):
        name = c.name[:8]
        src = next((args.scene / "images").glob(f"{name}.*"))
        img = cv2.imread(str(src), cv2.IMREAD_UNCHANGED)
        out = correct(img, np.asarray(io.read_cam(c).K, np.float64), angular_velocity(E, v), args.readout)
        cv2.imwrite(str(args.out / "images" / (src.stem + ".png")), out)  # lossless: no second JPEG pass


if __name__ == "__main__":
    main()
