"""What the views saw at each mesh vertex: free-space evidence from the workspace's depth maps.

A view *sees* a vertex where the vertex projects into its depth map, in front of the camera, onto
a confident pixel. There the view's depth says one of three things:

- **support**: the map's depth at that pixel is within ``rel`` (relative) of the vertex's depth:
  the view saw a surface there;
- **violation**: the pixel has a confident depth and the vertex lies in front of every confident
  depth of the 3x3 window around it by more than ``rel``: the view looked through that place and saw a surface
  behind it, so the place is empty and the vertex invented. The window minimum, not the pixel: next to a depth
  edge a vertex on the near side projects half a pixel onto the far side, and would read as seen
  through on every silhouette;
- nothing (the vertex is behind the observed surface, hidden from that view).

``evidence(verts, views, rel) -> (support [V] int, violation [V] int)``: counts over the views.
``workspace_views(ws, conf_min)`` yields the workspace's views one at a time (bounded memory),
read through fusion's workspace reader (the same files, checks and camera scaling fusion uses).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Iterable, Iterator

import numpy as np


@dataclass
class DepthView:
    """One view's depth map [H,W] f32 (0 = no estimate, or not confident), K [3,3] at the map's
    resolution, E [4,4] world -> camera."""

    depth: np.ndarray
    K: np.ndarray
    E: np.ndarray


Views = Callable[[], Iterable[DepthView]]  # a fresh pass over the views each call


def workspace_views(ws, conf_min: float) -> Iterator[DepthView]:
    """WS/depth, WS/confidence and WS/cams as DepthViews; pixels with confidence below ``conf_min``
    are dropped (no confidence map: every pixel with a depth counts)."""
    from ..fusion.views import WorkspaceSource, depth_camera

    src = WorkspaceSource(ws, use_normals=False)
    for v in src.ids:
        depth, cam, img = src.load(v)
        cam = depth_camera(depth, cam, img.shape[:2] if img is not None else None, src.where(v))
        conf, _ = src.confidence(v)
        depth = np.asarray(depth, np.float32)
        if conf is not None and conf_min > 0:
            depth = np.where(conf >= conf_min, depth, 0).astype(np.float32)
        yield DepthView(depth, np.asarray(cam.K, np.float64), np.asarray(cam.extrinsic, np.float64))


def evidence(verts: np.ndarray, views: Iterable[DepthView], rel: float,
             chunk: int = 1_000_000) -> tuple[np.ndarray, np.ndarray]:
    """Per vertex [V,3]: how many views support it and how many see through it (module doc)."""
    import cv2

    verts = np.asarray(verts, np.float64)
    support = np.zeros(len(verts), np.int32)
    violation = np.zeros(len(verts), np.int32)
    for view in views:
        h, w = view.depth.shape
        d = np.where(view.depth > 0, view.depth, np.inf).astype(np.float32)
        near = cv2.erode(d, np.ones((3, 3), np.uint8), borderType=cv2.BORDER_REPLICATE)  # window minimum
        R, t, K = view.E[:3, :3], view.E[:3, 3], view.K
        for a in range(0, len(verts), chunk):  # [chunk,3] temporaries, not [V,3] ones
            X = verts[a:a + chunk] @ R.T + t
            z = X[:, 2]
            zs = np.where(z > 0, z, 1.0)
            u = np.rint(K[0, 0] * X[:, 0] / zs + K[0, 1] * X[:, 1] / zs + K[0, 2])
            y = np.rint(K[1, 1] * X[:, 1] / zs + K[1, 2])
            inside = (z > 0) & (u >= 0) & (u < w) & (y >= 0) & (y < h)
            i = np.flatnonzero(inside)
            ui, yi, zi = u[i].astype(np.int64), y[i].astype(np.int64), z[i]
            here = d[yi, ui]
            seen = np.isfinite(here)  # no estimate at its pixel: this view says nothing
            support[a + i] += seen & (np.abs(zi - here) <= rel * here)
            violation[a + i] += seen & (zi < near[yi, ui] * (1 - rel))
    return support, violation


__all__ = ["DepthView", "Views", "evidence", "workspace_views"]
