"""A top view of the cameras and SfM's sparse points (PNG bytes), drawn with OpenCV."""

from __future__ import annotations

import cv2
import numpy as np

from ..io import Camera


def _up(cams: list[Camera]) -> np.ndarray:
    """World 'up': the mean of the cameras' up axes (-y of the OpenCV frame); people hold
    cameras upright, and SfM frames have no fixed up."""
    up = np.mean([-c.R[1] for c in cams], 0)
    n = np.linalg.norm(up)
    return up / n if n > 1e-9 else np.array([0.0, 0.0, 1.0])


def top_view(cams: list[Camera], ids: list[int], points: np.ndarray | None = None,
             rgb: np.ndarray | None = None, size: int = 720) -> bytes:
    """PNG of cameras (dots with a viewing-direction tick, labelled by view id) and points, seen
    from above: projected on the plane orthogonal to the cameras' mean up axis."""
    up = _up(cams)
    a = np.cross(up, [1.0, 0, 0] if abs(up[0]) < 0.9 else [0, 1.0, 0])
    a /= np.linalg.norm(a)
    b = np.cross(up, a)
    centres = np.array([c.center for c in cams])
    P = np.stack([a, b])  # [2,3] world -> plane
    c2 = centres @ P.T
    allp = c2 if points is None or not len(points) else np.concatenate([c2, points @ P.T])
    lo, hi = np.percentile(allp, 1, 0), np.percentile(allp, 99, 0)
    lo, hi = np.minimum(lo, c2.min(0)), np.maximum(hi, c2.max(0))
    span = max(float((hi - lo).max()), 1e-9)
    margin = 40
    scale = (size - 2 * margin) / span
    mid = (lo + hi) / 2

    def px(q: np.ndarray) -> np.ndarray:
        return np.rint((q - mid) * [scale, -scale] + size / 2).astype(np.int32)

    img = np.full((size, size, 3), 250, np.uint8)
    if points is not None and len(points):
        p = px(points @ P.T)
        ok = np.all((p >= 0) & (p < size), 1)
        col = rgb[ok][:, ::-1] if rgb is not None else np.full((ok.sum(), 3), 120, np.uint8)
        col = (0.7 * col + 0.3 * 120).astype(np.uint8)  # muted so the cameras stand out
        r = 2 if ok.sum() < 5000 else 0  # a sparse SfM model is a few hundred points: draw them bigger
        for dy in range(-r, r + 1):
            for dx in range(-r, r + 1):
                y, x = np.clip(p[ok, 1] + dy, 0, size - 1), np.clip(p[ok, 0] + dx, 0, size - 1)
                img[y, x] = col
    tick = 0.06 * span
    for cam, i, c in zip(cams, ids, px(c2)):
        fwd = cam.R[2] - up * (cam.R[2] @ up)  # viewing direction, on the plane
        n = np.linalg.norm(fwd)
        if n > 1e-9:
            tip = px((cam.center + fwd / n * tick) @ P.T)
            cv2.line(img, tuple(map(int, c)), tuple(map(int, tip)), (40, 90, 220), 2, cv2.LINE_AA)
        cv2.circle(img, tuple(map(int, c)), 5, (20, 40, 200), -1, cv2.LINE_AA)
        cv2.putText(img, str(i), (int(c[0]) + 7, int(c[1]) - 7), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (30, 30, 30),
                    1, cv2.LINE_AA)
    bar = 10 ** np.floor(np.log10(span / 4))  # a scale bar in scene units
    x0, y0 = margin, size - 18
    cv2.line(img, (x0, y0), (x0 + int(bar * scale), y0), (0, 0, 0), 2)
    cv2.putText(img, f"{bar:g} units", (x0, y0 - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1,
                cv2.LINE_AA)
    ok, buf = cv2.imencode(".png", img)
    return buf.tobytes() if ok else b""
