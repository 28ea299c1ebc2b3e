"""Binary little-endian PLY clouds and meshes (plyfile)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import GomvsError
from .atomic import atomic_save


def write_ply(path: Path, xyz: np.ndarray, rgb: np.ndarray | None = None, normals: np.ndarray | None = None,
              extra: dict[str, np.ndarray] | None = None) -> None:
    """Binary little-endian PLY: float32 x y z, uchar red green blue, float32 nx ny nz, then extras."""
    from plyfile import PlyData, PlyElement

    xyz = np.asarray(xyz)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    cols = [xyz[:, 0], xyz[:, 1], xyz[:, 2]]
    if rgb is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
        rgb = np.clip(np.asarray(rgb), 0, 255).astype(np.uint8)
        cols += [rgb[:, 0], rgb[:, 1], rgb[:, 2]]
    if normals is not None:
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
        cols += [normals[:, 0], normals[:, 1], normals[:, 2]]
    for name, values in (extra or {}).items():
        values = np.asarray(values)
        fields.append((name, "<f4" if values.dtype.kind == "f" else "<i4"))
        cols.append(values)
    vertex = np.empty(len(xyz), dtype=fields)
    for (name, _), col in zip(fields, cols):
        vertex[name] = col
    atomic_save(Path(path), lambda p: PlyData([PlyElement.describe(vertex, "vertex")], byte_order="<").write(str(p)))


def read_ply(path: Path) -> dict[str, np.ndarray]:
    """Read a PLY (ascii or binary, float or double coordinates) into a dict.

    Keys: ``xyz`` float64 [N,3]; ``rgb`` uint8 [N,3] and ``normals`` float32 [N,3] when present;
    ``faces`` int64 [M,3] when the file has triangles; every other vertex property by name.
    """
    from plyfile import PlyData

    path = Path(path)
    if not path.exists():
        raise GomvsError(f"{path}: point cloud not found")
    try:
        ply = PlyData.read(str(path))
        v = ply["vertex"].data
    except Exception as e:  # plyfile raises several types on malformed files
        raise GomvsError(f"{path}: not a readable PLY file ({e})") from None
    names = v.dtype.names or ()
    missing = [c for c in "xyz" if c not in names]
    if missing:
        raise GomvsError(f"{path}: the PLY's vertices have no {', '.join(missing)} property; a point cloud needs "
                         "'property float x', 'y' and 'z'")
    try:
        out = {"xyz": np.stack([v["x"], v["y"], v["z"]], 1).astype(np.float64)}
    except (TypeError, ValueError) as e:  # list-typed coordinates
        raise GomvsError(f"{path}: unreadable vertex coordinates ({e})") from None
    if {"red", "green", "blue"} <= set(names):
        out["rgb"] = np.stack([v["red"], v["green"], v["blue"]], 1).astype(np.uint8)
    if {"nx", "ny", "nz"} <= set(names):
        out["normals"] = np.stack([v["nx"], v["ny"], v["nz"]], 1).astype(np.float32)
    for n in names:
        if n not in ("x", "y", "z", "red", "green", "blue", "nx", "ny", "nz"):
            out[n] = np.asarray(v[n])
    if "face" in ply and ply["face"].count > 0:
        key = "vertex_indices" if "vertex_indices" in ply["face"].data.dtype.names else ply["face"].data.dtype.names[0]
        faces = ply["face"].data[key]
        tri = [f for f in faces if len(f) >= 3]
        if tri:
            out["faces"] = np.array([f[:3] for f in tri], dtype=np.int64)
    return out
