"""Camera geometry in the workspace convention (OpenCV frame, world->camera extrinsic,
integer-pixel back-projection through K^-1 [x, y, 1])."""

from __future__ import annotations

import numpy as np

from .io import pixel_rays


def backproject(depth: np.ndarray, K: np.ndarray, extrinsic: np.ndarray) -> np.ndarray:
    """Depth [H,W] -> world points [H,W,3] (float64); zero depth gives the camera centre."""
    h, w = depth.shape
    cam = pixel_rays(K, h, w).astype(np.float64) * depth[None].astype(np.float64)  # [3,H,W]
    R, t = extrinsic[:3, :3], extrinsic[:3, 3]
    world = R.T @ (cam.reshape(3, -1) - t[:, None])
    return world.T.reshape(h, w, 3)


def project(points: np.ndarray, K: np.ndarray, extrinsic: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World points [N,3] -> pixel coordinates [N,2] and z-depth [N] in that camera."""
    cam = points @ extrinsic[:3, :3].T + extrinsic[:3, 3]
    z = cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (cam @ K.T)[:, :2] / z[:, None]
    return uv, z


def camera_center(extrinsic: np.ndarray) -> np.ndarray:
    return -extrinsic[:3, :3].T @ extrinsic[:3, 3]
