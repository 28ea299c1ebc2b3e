"""Look-at-able PNG previews written beside the data (depth, normals, confidence)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .io import atomic_write_bytes


def write_png(path: Path, bgr: np.ndarray) -> None:
    import cv2

    ok, buf = cv2.imencode(".png", bgr)
    if ok:
        atomic_write_bytes(Path(path), buf.tobytes())


def depth_png(path: Path, depth: np.ndarray, lo: float | None = None, hi: float | None = None) -> None:
    """Turbo colour map over the 2nd..98th percentile of valid depth; no estimate (0) is black."""
    import cv2

    valid = np.isfinite(depth) & (depth > 0)
    if lo is None or hi is None:
        if valid.any():
            lo, hi = np.percentile(depth[valid], [2, 98])
        else:
            lo, hi = 0.0, 1.0
    scaled = np.clip((depth - lo) / max(hi - lo, 1e-12), 0, 1)
    bgr = cv2.applyColorMap((255 * (1 - scaled)).astype(np.uint8), cv2.COLORMAP_TURBO)
    bgr[~valid] = 0
    write_png(path, bgr)


def normal_png(path: Path, normal: np.ndarray) -> None:
    """Normals [3,H,W] in [-1,1] shown as (n+1)/2 RGB, the usual convention; invalid (0) is black."""
    import cv2

    rgb = np.clip((normal.transpose(1, 2, 0) + 1) * 127.5, 0, 255).astype(np.uint8)
    rgb[np.abs(normal).sum(0) == 0] = 0
    write_png(path, cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))


def confidence_png(path: Path, conf: np.ndarray) -> None:
    """Confidence in [0,1] as a grey-to-white-hot colour map (inferno)."""
    import cv2

    c = (255 * np.clip(np.nan_to_num(conf), 0, 1)).astype(np.uint8)
    write_png(path, cv2.applyColorMap(c, cv2.COLORMAP_INFERNO))


def _splat(xyz: np.ndarray, rgb: np.ndarray, K: np.ndarray, E: np.ndarray, hw: tuple[int, int],
           radius: int = 1) -> np.ndarray:
    """Point splats [H,W,3] uint8 with a painter's z-buffer (background dark grey): points sorted far
    to near and written in that order, so the nearest splat ends up in each pixel."""
    h, w = hw
    cam = xyz @ E[:3, :3].T + E[:3, 3]
    z = cam[:, 2]
    front = z > 1e-9
    uv = (cam[front] @ K.T)[:, :2] / z[front, None]
    order = np.argsort(-z[front], kind="stable")
    u = np.rint(uv[order, 0]).astype(np.int64)
    v = np.rint(uv[order, 1]).astype(np.int64)
    col = rgb[front][order]
    dx, dy = (a.reshape(-1) for a in np.meshgrid(np.arange(-radius, radius + 1), np.arange(-radius, radius + 1)))
    uu, vv = u[:, None] + dx[None], v[:, None] + dy[None]  # [N, k], point-major, far to near
    ok = (uu >= 0) & (uu < w) & (vv >= 0) & (vv < h)
    pix = (vv * w + uu)[ok]
    cols = np.repeat(col, len(dx), 0)[ok.reshape(-1)]
    last = len(pix) - 1 - np.unique(pix[::-1], return_index=True)[1]  # the nearest write per pixel
    out = np.full((h * w, 3), 32, np.uint8)
    out[pix[last]] = cols[last]
    return out.reshape(h, w, 3)


def cloud_png(path: Path, xyz: np.ndarray, rgb: np.ndarray, K: np.ndarray, E: np.ndarray,
              hw: tuple[int, int], width: int = 640) -> None:
    """A look-at-able render of a point cloud: the view from camera (K, E) at image size hw beside
    an oblique view (the same camera orbited 30 degrees about the cloud's median point)."""
    import cv2

    xyz = np.asarray(xyz, np.float64)
    h, w = hw
    s = width / w
    Ks = K.copy().astype(np.float64)
    Ks[:2] *= s
    size = (max(1, int(round(h * s))), width)
    left = _splat(xyz, rgb, Ks, E, size)
    centre = np.median(xyz, 0) if len(xyz) else np.zeros(3)
    right = _splat(xyz, rgb, Ks, orbit_extrinsic(E, centre), size)
    write_png(path, cv2.cvtColor(np.concatenate([left, right], 1), cv2.COLOR_RGB2BGR))


def orbit_extrinsic(E: np.ndarray, centre: np.ndarray, degrees: float = 30.0, back: float = 1.2) -> np.ndarray:
    """Camera E orbited about its y axis (up in the image) around a world point, then moved back
    by ``back`` x its distance: an oblique second look at what E sees."""
    a = np.deg2rad(degrees)
    Ry = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    R, t = E[:3, :3], E[:3, 3]
    c_cam = R @ centre + t  # orbit in the camera frame around the centre
    E2 = np.eye(4)
    E2[:3, :3], E2[:3, 3] = Ry @ R, Ry @ (t - c_cam) + c_cam * back
    return E2
