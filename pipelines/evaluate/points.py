"""Point-set operations shared by the evaluators: loading, mesh up-sampling, greedy thinning, voxel cells.

Everything here is vectorised: no Python loop runs over points or triangles (loops run over a
handful of batches or rounds).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .. import io, log
from ..errors import GomvsError
from . import native

# ------------------------------------------------------------------------------------------ loading
_PLY_SCALARS = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
                "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
                "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}


def read_xyz(path: Path) -> np.ndarray:
    """The vertices' x, y, z [N,3] of a PLY, in the file's own float type (float32 stays float32).

    A binary PLY whose first element is the vertex list with scalar properties only (what scanners
    and MVS tools write) is read with one np.fromfile: 20x faster than plyfile's parse, which
    matters for the 2 M-point clouds of a benchmark. Anything else goes through io.read_ply."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            head = f.read(65536)
    except OSError:
        return io.read_ply(path)["xyz"]
    end = head.find(b"end_header")
    lines = head[:max(end, 0)].decode("latin-1").split("\n")
    fmt = [ln.split() for ln in lines if ln.startswith("format ")]
    elements = [ln.split() for ln in lines if ln.startswith("element ")]
    order = {"binary_little_endian": "<", "binary_big_endian": ">"}.get(
        fmt[0][1] if fmt and len(fmt[0]) > 1 else "")
    if end < 0 or order is None or not elements or elements[0][1:2] != ["vertex"] or len(elements[0]) != 3:
        return io.read_ply(path)["xyz"]
    fields = []
    for ln in lines[[i for i, ln in enumerate(lines) if ln.startswith("element ")][0] + 1:]:
        words = ln.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] != "property":
            break
        if len(words) != 3 or words[1] not in _PLY_SCALARS:
            return io.read_ply(path)["xyz"]  # a list property: plyfile parses it
        fields.append((words[2], order + _PLY_SCALARS[words[1]]))
    names = [n for n, _ in fields]
    if not {"x", "y", "z"} <= set(names) or len(set(names)) != len(names) or not elements[0][2].isdigit():
        return io.read_ply(path)["xyz"]
    offset = end + len(b"end_header")
    offset += 2 if head[offset:offset + 2] == b"\r\n" else 1
    n = int(elements[0][2])
    data = np.fromfile(path, np.dtype(fields), count=n, offset=offset)
    if len(data) < n:
        return io.read_ply(path)["xyz"]  # truncated: plyfile's error names it
    kind = np.result_type(*(data.dtype[c] for c in "xyz"))
    kind = kind if kind.kind == "f" else np.float64
    return np.stack([data[c] for c in "xyz"], 1).astype(kind.newbyteorder("="), copy=False)


def load_cloud(path: Path, mode: str = "auto", dst: float = 0.2) -> tuple[np.ndarray, dict]:
    """Read a PLY into float64 [N,3] points; a mesh is up-sampled with :func:`mesh_supsamp`.

    ``mode``: "points" uses the vertices only, "mesh" requires faces, "auto" samples faces when the
    file has any and otherwise treats it as a point cloud (DTUeval-python crashes there instead).
    Returns (points, info) where info records what was read.
    """
    path = Path(path)
    if not path.is_file():
        raise GomvsError(f"{path}: reconstruction not found; give a .ply point cloud or mesh")
    ply = io.read_ply(path)
    xyz = ply["xyz"]
    faces = ply.get("faces")
    info = {"path": str(path), "vertices": int(len(xyz)), "faces": int(0 if faces is None else len(faces))}
    if len(xyz) == 0:
        raise GomvsError(f"{path}: the PLY has no vertices; nothing to evaluate")
    if not np.isfinite(xyz).all():
        bad = int((~np.isfinite(xyz).all(1)).sum())
        log.warn(f"{path}: dropping {bad} vertices with NaN/inf coordinates")
        xyz = xyz[np.isfinite(xyz).all(1)]
    if mode == "mesh" and faces is None:
        raise GomvsError(f"{path}: --mode mesh but the PLY has no faces; use --mode points (or auto)")
    if faces is not None and mode != "points":
        if faces.min() < 0 or faces.max() >= len(ply["xyz"]):
            raise GomvsError(f"{path}: a face refers to a vertex that does not exist; the mesh is corrupt")
        samples = mesh_supsamp(ply["xyz"], faces, dst)
        info["samples"] = int(len(samples))
        xyz = np.concatenate([xyz, samples])
        info["representation"] = "mesh"
    else:
        info["representation"] = "points"
    return xyz, info


def mesh_supsamp(vertices: np.ndarray, faces: np.ndarray, dst: float, chunk: int = 4_000_000) -> np.ndarray:
    """The official DTU triangle up-sampling (MeshSupSamp.cpp): returns the added samples [M,3].

    Per triangle (v0, v1, v2) with e1 = v1 - v0, e2 = v2 - v0: Thr = dst * sqrt(|e1| |e2| / |e1 x e2|),
    n_i = floor(|e_i| / Thr), and samples v0 + k1 e1 + k2 e2 at k_i = (c_i + 0.5) / n_i wherever
    k1 + k2 < 1. (c_i = n_i gives k_i > 1, so c_i only runs to n_i - 1.) Degenerate triangles add
    nothing, as in the mex (Thr = inf) and DTUeval-python (dropped).
    """
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    v0 = v[f[:, 0]]
    e1, e2 = v[f[:, 1]] - v0, v[f[:, 2]] - v0
    l1, l2 = np.linalg.norm(e1, axis=1), np.linalg.norm(e2, axis=1)
    a2 = np.linalg.norm(np.cross(e1, e2), axis=1)
    ok = a2 > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        thr = dst * np.sqrt(l1 * l2 / np.where(ok, a2, 1.0))
        n1 = np.where(ok, np.floor(l1 / thr), 0).astype(np.int64)
        n2 = np.where(ok, np.floor(l2 / thr), 0).astype(np.int64)
    count = n1 * n2
    tri = np.flatnonzero(count > 0)
    out = []
    # chunks of triangles whose candidate grids hold about `chunk` points, to bound memory
    csum = np.cumsum(count[tri])
    starts = np.searchsorted(csum, np.arange(0, csum[-1] if len(csum) else 0, chunk), side="right")
    bounds = list(starts) + [len(tri)]
    for a, b in zip(bounds[:-1], bounds[1:]):
        if b <= a:
            continue
        t = tri[a:b]
        cnt = count[t]
        rep = np.repeat(np.arange(len(t)), cnt)
        local = np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        m2 = n2[t][rep]
        c1, c2 = local // m2, local % m2
        k1 = (c1 + 0.5) / n1[t][rep]
        k2 = (c2 + 0.5) / m2
        keep = k1 + k2 < 1
        ti, k1, k2 = t[rep[keep]], k1[keep, None], k2[keep, None]
        out.append(k1 * e1[ti] + k2 * e2[ti] + v0[ti])
    return np.concatenate(out) if out else np.zeros((0, 3))


# ------------------------------------------------------------------------------------------ thinning
def spatial_order(points: np.ndarray, cell: float) -> np.ndarray:
    """A permutation that groups points by cells of side ``cell`` (row-major cell order).

    KD-tree queries issued in this order touch the tree coherently; on a randomly ordered cloud they
    run about 3x faster (the random reduction order would otherwise scatter every batch).
    """
    if len(points) == 0:
        return np.zeros(0, np.int64)
    if points.dtype == np.float32:
        fast = native.spatial_order32(points, cell)  # one pass and a radix sort, in C
        if fast is not None:
            return fast
    c = np.floor((points - points.min(0)) / cell).astype(np.int64)
    dims = c.max(0) + 1
    key = (c[:, 0] * dims[1] + c[:, 1]) * dims[2] + c[:, 2]
    fast = native.radix_argsort(key)  # 3-4x faster than numpy's sort of int64 keys
    return fast if fast is not None else np.argsort(key, kind="stable")


def _greedy_rounds(p: np.ndarray, prio: np.ndarray, dst: float) -> np.ndarray:
    """Sequential greedy thinning of ``p`` in increasing ``prio``, computed in parallel rounds.

    A point is kept iff no *kept* point of lower priority lies within ``dst`` (<=). Each round
    keeps every undecided point with no undecided lower-priority neighbour (all those neighbours
    are then decided and none was kept, or it would have been removed), then removes the
    higher-priority neighbours of the points just kept. By induction on the priority this is
    exactly the sequential result; with random priorities the rounds are few (O(log^2 n)).
    """
    from scipy.spatial import cKDTree  # (imported on use: only the numpy path needs it)

    m = len(p)
    state = np.zeros(m, np.int8)  # 0 undecided, 1 kept, 2 removed
    if m == 0:
        return state.astype(bool)
    pairs = cKDTree(p).query_pairs(dst, output_type="ndarray")
    first = prio[pairs[:, 0]] < prio[pairs[:, 1]]
    src = np.where(first, pairs[:, 0], pairs[:, 1]).astype(np.int32)  # the lower-priority end
    tgt = np.where(first, pairs[:, 1], pairs[:, 0]).astype(np.int32)
    del pairs, first
    while len(src):
        blocked = np.zeros(m, bool)
        blocked[tgt] = True
        kept_now = (state == 0) & ~blocked
        state[kept_now] = 1
        state[tgt[kept_now[src]]] = 2
        live = (state[src] == 0) & (state[tgt] == 0)
        src, tgt = src[live], tgt[live]
    state[state == 0] = 1
    return state == 1


def reduce_points(pts: np.ndarray, dst: float = 0.2, seed: int | None = 0,
                  order: np.ndarray | None = None) -> np.ndarray:
    """reducePts_haa: greedy maximal subset with pairwise distances > dst, in a random order.

    Returns a bool keep-mask over ``pts``. ``order`` (a permutation: the processing order)
    overrides the seeded one; ``seed=None`` draws a fresh order like the official, unseeded code.

    How it avoids listing every close pair of a dense cloud (34 M pairs and 5 s for 2 M points):
    the order is cut into growing batches. A point of a batch within ``dst`` of a point kept by an
    earlier batch is removed at once (a k=1 query: removal needs one kept neighbour, and only kept
    points ever remove points); the survivors are resolved among themselves by
    :func:`_greedy_rounds`. That is the sequential greedy exactly. Work happens in a spatially
    sorted copy so that every query runs in a coherent order. Where the C kernels build
    (:mod:`.native`) the sequential loop runs as written instead, over a hash of kept points.
    """
    n = len(pts)
    if order is None:
        order = np.random.default_rng(seed).permutation(n)
    fast = native.greedy_thin(pts, order, dst)  # the sequential loop itself, in C (~10x faster)
    if fast is not None:
        return fast
    from scipy.spatial import cKDTree

    srt = spatial_order(np.asarray(pts, np.float64), 1.0)
    p = np.asarray(pts, np.float64)[srt]
    rank = np.empty(n, np.int64)
    rank[np.asarray(order)] = np.arange(n)
    rank = rank[srt]  # processing rank of each sorted point
    keep = np.zeros(n, bool)  # over the sorted points
    b = max(min(n, 50_000), n // 16)
    bounds = [0]
    while bounds[-1] < n:
        bounds.append(min(n, bounds[-1] + b))
        b *= 2
    batch_of = np.searchsorted(np.array(bounds[1:]), rank, side="right")
    reach = np.nextafter(dst, np.inf)  # scipy's upper bound is strict; <= dst is wanted
    for k in range(len(bounds) - 1):
        batch = np.flatnonzero(batch_of == k)  # ascending = spatially sorted
        if k:
            d, _ = cKDTree(p[keep]).query(p[batch], k=1, distance_upper_bound=reach, workers=-1)
            batch = batch[~(d <= dst)]
        keep[batch[_greedy_rounds(p[batch], rank[batch], dst)]] = True
    out = np.zeros(n, bool)
    out[srt[keep]] = True
    return out


# ------------------------------------------------------------------------------------------ cells
def voxel_inverse(voxel: float) -> np.float32:
    """ETH3D's ``voxel_size_inv = 1.0 / voxel_size``: the float voxel size, divided in double, stored
    as float (1/0.01 gives exactly 100)."""
    return np.float32(1.0 / float(np.float32(voxel)))


def cell_coords(points: np.ndarray, voxel: float, shift: float) -> np.ndarray:
    """ETH3D's CalcCellCoordinates [N,3] int64: ``floor(p * float(1/voxel) + shift)``, every step in
    float32. Multiplying by the rounded inverse is not dividing by the voxel size: a point lying on
    a voxel plane (x = 0.07) lands in the cell below (0.07f * 100 = 6.9999995) or above depending on
    its float value, and the official program decides that with exactly these float operations."""
    p = np.asarray(points, np.float32)
    v = p * voxel_inverse(voxel) + np.float32(shift)  # two float32 roundings, as the C++ does
    return np.floor(v).astype(np.int64)


def cell_ids(points: np.ndarray, voxel: float, shift: float) -> np.ndarray:
    """Dense ids [N] of the ETH3D voxel cells of :func:`cell_coords`, numbered in sorted cell order
    (np.unique's inverse)."""
    fast = native.cell_ids(points, voxel_inverse(voxel), np.float32(shift))  # one pass and a radix sort, in C
    if fast is not None:
        return fast
    c = cell_coords(points, voxel, shift)
    if len(c) == 0:
        return np.zeros(0, np.int64)
    c -= c.min(0)
    dims = c.max(0) + 1
    key = (c[:, 0] * dims[1] + c[:, 1]) * dims[2] + c[:, 2]
    return np.unique(key, return_inverse=True)[1].ravel()
