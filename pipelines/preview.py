"""Look-at-able PNG previews written beside the data (depth, normals, confidence)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from .io import atomic_write_bytes


def _png(path: Path, bgr: np.ndarray) -> None:
    ok, buf = cv2.imencode(".png", bgr)
    if ok:
        atomic_write_bytes(Path(path), buf.tobytes())


def depth_png(path: Path, depth: np.ndarray, lo: float | None = None, hi: float | None = None) -> None:
    """Turbo colour map over the 2nd..98th percentile of valid depth; no estimate (0) is black."""
    valid = np.isfinite(depth) & (depth > 0)
    if lo is None or hi is None:
        if valid.any():
            lo, hi = np.percentile(depth[valid], [2, 98])
        else:
            lo, hi = 0.0, 1.0
    scaled = np.clip((depth - lo) / max(hi - lo, 1e-12), 0, 1)
    bgr = cv2.applyColorMap((255 * (1 - scaled)).astype(np.uint8), cv2.COLORMAP_TURBO)
    bgr[~valid] = 0
    _png(path, bgr)


def normal_png(path: Path, normal: np.ndarray) -> None:
    """Normals [3,H,W] in [-1,1] shown as (n+1)/2 RGB, the usual convention; invalid (0) is black."""
    rgb = np.clip((normal.transpose(1, 2, 0) + 1) * 127.5, 0, 255).astype(np.uint8)
    rgb[np.abs(normal).sum(0) == 0] = 0
    _png(path, cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))


def confidence_png(path: Path, conf: np.ndarray) -> None:
    """Confidence in [0,1] as a grey-to-white-hot colour map (inferno)."""
    c = (255 * np.clip(np.nan_to_num(conf), 0, 1)).astype(np.uint8)
    _png(path, cv2.applyColorMap(c, cv2.COLORMAP_INFERNO))
