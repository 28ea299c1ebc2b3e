"""Undo a rolling shutter's rotation in a video scene's frames: a copy of the scene, images corrected.

The product does this on import (`gomvs import SCENE -w WS --rolling-shutter R`); this script writes a
whole scene copy (cams/, gt_depth/ and names.json as they are) for the benchmarks that read a scene
folder (`bench_mvs.py --holo-dir`, `bench_pose_photo.py`). The math is
:mod:`pipelines.cameras.rolling_shutter`: per frame the angular velocity from the neighbouring
poses, each output pixel from the raw pixel its row's rotated camera saw.

    python benchmarks/rs_correct.py ../shared/data/hololens-office-video /tmp/holo-rs --readout 0.06

Nothing in SCENE is written.
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

import cv2
import numpy as np

from pipelines import io
from pipelines.cameras.rolling_shutter import angular_velocities, unshear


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
    turn = angular_velocities([io.read_cam(c).extrinsic for c in cams], str(args.scene / "cams"))
    for v, c in enumerate(cams):
        name = c.name[:8]
        src = next((args.scene / "images").glob(f"{name}.*"))
        img = cv2.imread(str(src), cv2.IMREAD_UNCHANGED)
        out = unshear(img, np.asarray(io.read_cam(c).K, np.float64), turn[v], args.readout)
        cv2.imwrite(str(args.out / "images" / (src.stem + ".png")), out)  # lossless: no second JPEG pass


if __name__ == "__main__":
    main()
