"""A look-at-able render of a triangle mesh (ray cast, vertex colours, Lambert shading)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ..preview import orbit_extrinsic, write_png


def render(vertices: np.ndarray, triangles: np.ndarray, colors: np.ndarray | None, K: np.ndarray,
           E: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """The mesh seen by camera (K, E) at size hw: [H,W,3] uint8 RGB, background dark grey.

    Each pixel takes the barycentric mix of its triangle's vertex colours (light grey without
    colours), shaded by |cos| between the face normal and the ray (headlight), so shape reads
    even where the colours are flat."""
    import open3d as o3d

    h, w = hw
    out = np.full((h, w, 3), 32, np.uint8)
    if len(triangles) == 0:
        return out
    mesh = o3d.t.geometry.TriangleMesh()
    mesh.vertex.positions = o3d.core.Tensor(np.ascontiguousarray(vertices, np.float32))
    mesh.triangle.indices = o3d.core.Tensor(np.ascontiguousarray(triangles, np.int32))
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(mesh)
    rays = o3d.t.geometry.RaycastingScene.create_rays_pinhole(
        o3d.core.Tensor(K, o3d.core.float64), o3d.core.Tensor(E, o3d.core.float64), w, h)
    hit = rc.cast_rays(rays)
    ok = np.isfinite(hit["t_hit"].numpy())
    if not ok.any():
        return out
    prim = hit["primitive_ids"].numpy()[ok].astype(np.int64)
    uv = hit["primitive_uvs"].numpy()[ok]
    nrm = hit["primitive_normals"].numpy()[ok]
    d = rays.numpy()[ok][:, 3:]
    shade = np.abs((nrm * d).sum(1)) / np.maximum(np.linalg.norm(d, axis=1), 1e-12)
    if colors is not None and len(colors) == len(vertices):
        tri = triangles[prim]
        bary = np.stack([1 - uv.sum(1), uv[:, 0], uv[:, 1]], 1)
        base = np.einsum("nk,nkc->nc", bary, colors[tri].astype(np.float32))
    else:
        base = np.full((len(prim), 3), 200.0, np.float32)
    out[ok] = np.clip(base * (0.5 + 0.6 * shade[:, None]), 0, 255).astype(np.uint8)
    return out


def mesh_png(path: Path, vertices: np.ndarray, triangles: np.ndarray, colors: np.ndarray | None,
             K: np.ndarray, E: np.ndarray, hw: tuple[int, int], width: int = 640) -> None:
    """Like preview.cloud_png for a mesh: the view of camera (K, E) beside the same camera orbited
    30 degrees about the mesh's median vertex."""
    h, w = hw
    s = width / w
    Ks = np.asarray(K, np.float64).copy()
    Ks[:2] *= s
    size = (max(1, int(round(h * s))), width)
    centre = np.median(vertices, 0) if len(vertices) else np.zeros(3)
    views = [render(vertices, triangles, colors, Ks, E, size),
             render(vertices, triangles, colors, Ks, orbit_extrinsic(E, centre), size)]
    write_png(path, cv2.cvtColor(np.concatenate(views, 1), cv2.COLOR_RGB2BGR))
