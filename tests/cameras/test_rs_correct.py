"""pipelines.cameras.rolling_shutter (behind benchmarks/rs_correct.py and `gomvs import --rolling-shutter`):
a rolling-shutter frame of a turning camera is put back where the recorded (middle-row) pose sees it."""

from __future__ import annotations

import cv2
import numpy as np

from pipelines.cameras import rolling_shutter as rs


def _rolled(K, w, readout, h, wd, x0):
    """Raw frame of vertical line x = x0 (at the middle-row pose) seen by a rolling shutter: row y is
    exposed at t = readout * (y / h - 1/2), when the camera has turned by exp([w] t)."""
    img = np.zeros((h, wd), np.uint8)
    ys = np.linspace(-50, h + 50, 4000)
    p = np.linalg.inv(K) @ np.stack([np.full_like(ys, x0), ys, np.ones_like(ys)])
    for y in range(h):
        t = readout * (y / h - 0.5)
        R, _ = cv2.Rodrigues(w * t)
        uv = K @ (R @ p)
        u, v = uv[0] / uv[2], uv[1] / uv[2]
        x = np.interp(y, v, u)  # where the turned camera sees the line on this row
        img[y, int(round(x)) - 1: int(round(x)) + 2] = 255
    return img


def test_a_panning_frame_is_unsheared_to_its_recorded_pose():
    K = np.array([[495.0, 0, 270], [0, 495.0, 180], [0, 0, 1]])
    w = np.array([0.02, 0.15, 0.01])  # rad per frame step: ~9 deg, as the HoloLens video turns
    raw = _rolled(K, w, 0.1, 360, 540, 270.0)
    cols = lambda im: np.array([np.average(np.arange(540), weights=im[y].astype(float) + 1e-9)  # noqa: E731
                                for y in range(20, 340)])
    before = np.abs(cols(raw) - 270).max()
    fixed = np.abs(cols(rs.unshear(raw, K, w, 0.1)) - 270).max()
    assert before > 2.5  # the readout shears the line by 3 px at the ends ...
    assert fixed < 1.0  # ... and the corrected frame has it back on x = 270 within a pixel
    assert np.array_equal(rs.unshear(raw, K, w, 0.0), raw)  # no readout: the frame as it was
