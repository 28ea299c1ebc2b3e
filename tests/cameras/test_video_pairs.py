"""`gomvs import` of video frames without a pair.txt: the computed sources must share the reference's
view of the scene and still have a baseline.

A hand-held video (a camera walking a few cm per frame and turning a degree or two per frame, as
a person filming a room does) looks at surfaces 1-5 m away, but its cam files carry a generic depth
line (0.25-10 m) that says nothing about where the scene is. The old frustum score sampled that
range uniformly in depth and picked frames far along the walk (frame 0 of the HoloLens office set
got frames 19, 14, 15, 13 of 20), which see another part of the room.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from pipelines import log
from pipelines.cameras import import_scene
from pipelines.io import Camera, read_pair, write_cam
from pipelines.synth.cameras import look_at
from pipelines.workspace import Workspace

W, H, F = 108, 72, 100.0  # a 540x360, f=500 video frame at 1/5 (only the geometry matters)


def _video(root: Path, seed: int, frames: int = 20) -> list[Camera]:
    """A walk with a slow pan and hand jitter; returns the cameras it wrote (images are blank)."""
    rng = np.random.default_rng(seed)
    K = np.array([[F, 0, (W - 1) / 2], [0, F, (H - 1) / 2], [0, 0, 1]])
    yaw0, pan = rng.uniform(0, 2 * np.pi), np.radians(rng.uniform(2.0, 4.0)) * rng.choice([-1, 1])
    walk = np.array([np.cos(yaw0 + 1.2), np.sin(yaw0 + 1.2), 0.0]) * rng.uniform(0.04, 0.07)
    cams = []
    (root / "cams").mkdir(parents=True)
    (root / "images").mkdir()
    for i in range(frames):
        C = np.array([0.0, 0.0, 1.5]) + i * walk + rng.normal(0, 0.005, 3)
        yaw = yaw0 + i * pan
        target = C + np.array([np.cos(yaw), np.sin(yaw), rng.normal(-0.15, 0.02)])
        cam = Camera(look_at(C, target, roll=rng.normal(0, 0.02)), K.copy(), 0.25, (10 - 0.25) / 191, 192,
                     10.0)
        write_cam(root / "cams" / f"{i:08d}_cam.txt", cam)
        cv2.imwrite(str(root / "images" / f"{i:08d}.jpg"), np.full((H, W, 3), 128, np.uint8))
        cams.append(cam)
    return cams


def _shared(ref: Camera, src: Camera, depths=(1.2, 2.5, 5.0)) -> tuple[float, float]:
    """(share of the reference's pixels, at scene depths, that land inside the source; median
    triangulation angle there in degrees)."""
    ys, xs = np.mgrid[0:H:4, 0:W:4]
    rays = np.linalg.inv(ref.K) @ np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)])
    inside, angles = [], []
    for d in depths:
        X = ref.R.T @ (rays * d - ref.t[:, None])  # world points [3,N]
        pc = src.R @ X + src.t[:, None]
        uv = (src.K @ pc)[:2] / np.maximum(pc[2], 1e-9)
        inside.append((pc[2] > 0) & (uv[0] >= 0) & (uv[0] < W) & (uv[1] >= 0) & (uv[1] < H))
        a, b = ref.center[:, None] - X, src.center[:, None] - X
        cos = (a * b).sum(0) / (np.linalg.norm(a, axis=0) * np.linalg.norm(b, axis=0))
        angles.append(np.degrees(np.arccos(np.clip(cos, -1, 1))))
    return float(np.mean(inside)), float(np.median(np.concatenate(angles)))


@pytest.mark.parametrize("seed", [1, 2])
def test_video_sources_overlap_and_have_baseline(tmp_path, seed):
    log.setup(quiet=True)
    cams = _video(tmp_path / "video", seed)
    ws = Workspace(tmp_path / "ws")
    import_scene.run(ws, import_scene.ImportConf(scene=tmp_path / "video"))
    pairs = read_pair(ws.pair_path)
    shares, angles = [], []
    for ref, srcs in pairs.items():
        for s, _ in srcs[:4]:  # the depth stage's default uses the first four
            share, angle = _shared(cams[ref], cams[s])
            shares.append(share)
            angles.append(angle)
    shares, angles = np.array(shares), np.array(angles)
    # Depth samples uniform in depth picked frames 8-13 frames away on these walks (mean share 0.64 /
    # 0.65 for seeds 1 / 2, 10 % of the sources under 0.54 / 0.60, angles ~11 deg); uniform in 1/d
    # the neighbours a few frames away win (mean share 0.86 / 0.88, 10 % under 0.77 / 0.83).
    assert shares.mean() > 0.8 and np.quantile(shares, 0.1) > 0.65, (shares.mean(), np.quantile(shares, 0.1))
    # ... and are no near-duplicates of the reference: a baseline a sweep can triangulate with
    # (measured: 10 % of the sources under 1.4 / 1.7 deg)
    assert np.quantile(angles, 0.1) > 0.7, np.quantile(angles, 0.1)
