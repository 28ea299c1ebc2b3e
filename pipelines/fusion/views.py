"""Where fusion's views come from and where its points go, with bounded memory.

- Sources: :class:`ArraySource` (in-memory lists) and :class:`WorkspaceSource` (WS/depth,
  confidence, cams, images, normals), both giving a depth map with K at the depth's resolution.
- :class:`ViewCache` holds views for a known access schedule and evicts the one needed furthest
  ahead; :func:`reference_order` orders the reference views so that schedule stays local.
- Sinks: :class:`MemorySink` (arrays) and :class:`PlySink` (a PLY streamed to disk).
"""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from .. import log
from ..errors import GomvsError
from ..io import Camera, find_normal_file, read_confidence, read_depth, read_image, read_normal, view_name
from ..lazy import lazy_import
from ..workspace import Workspace

torch = lazy_import("torch")  # loaded when a view is (see pipelines/lazy.py)


# ---------------------------------------------------------------------------------------- inputs
@dataclass
class View:
    """One view as fusion needs it: depth [H,W] with K at the depth's resolution, E world->camera."""

    depth: torch.Tensor
    K: np.ndarray
    E: np.ndarray
    rgb: np.ndarray | None = None  # uint8 [Hi,Wi,3], any resolution
    xyz: torch.Tensor | None = None  # o3d: world XYZ image [3,H,W], made lazily
    with_depth: int = 0  # pixels with a depth estimate before any filtering

    def nbytes(self) -> int:
        n = self.depth.numel() * 4 + (self.rgb.nbytes if self.rgb is not None else 0)
        return n + (self.xyz.numel() * 4 if self.xyz is not None else 0)


class Source:
    """Where views come from (arrays in memory or a workspace); subclasses implement the readers."""

    ids: list[int]

    def load(self, v: int) -> tuple[np.ndarray, Camera, np.ndarray | None]:
        """(depth [H,W], camera with K at the image resolution, image or None)."""
        raise NotImplementedError

    def confidence(self, v: int) -> tuple[np.ndarray | None, tuple | None]:
        """(product confidence or None, (conf_1, conf_2, conf_3) or None)."""
        raise NotImplementedError

    def normal(self, v: int) -> np.ndarray | None:
        """Camera-frame unit normals [3,H,W] or None."""
        return None

    def where(self, v: int) -> str:
        return f"view {v}"


def depth_camera(depth: np.ndarray, cam: Camera, img_hw: tuple[int, int] | None, where: str) -> Camera:
    """K at the depth map's resolution (Camera.scaled by depth/image size); a K whose principal point
    falls outside the map means the cam file belongs to another image size: a clear error."""
    h, w = depth.shape
    if img_hw is not None and img_hw != (h, w):
        cam = cam.scaled(w / img_hw[1], h / img_hw[0])
    cx, cy = cam.K[0, 2], cam.K[1, 2]
    if not (0.05 * w < cx < 0.95 * w and 0.05 * h < cy < 0.95 * h):
        raise GomvsError(f"{where}: the camera's principal point ({cx:.1f}, {cy:.1f}) lies outside the {w}x{h} "
                         "depth map; K must be at the resolution of the image beside it (MVSNet cams at another "
                         "scale?); fix the cam file or re-import the scene")
    return cam


class ArraySource(Source):
    """In-memory lists indexed by view number (None entries = missing depth)."""

    def __init__(self, depths, confs, cams, images, normals=None, stage_confs=None):
        self.depths, self.confs, self.cams, self.images = depths, confs, cams, images
        self.normals, self.stage_confs = normals, stage_confs
        self.ids = [i for i, d in enumerate(depths) if d is not None]

    def load(self, v):
        img = self.images[v] if self.images is not None else None
        return np.asarray(self.depths[v], np.float32), self.cams[v], img

    def confidence(self, v):
        c = self.confs[v] if self.confs is not None else None
        s = self.stage_confs[v] if self.stage_confs is not None else None
        return c, s

    def normal(self, v):
        return self.normals[v] if self.normals is not None else None


class WorkspaceSource(Source):
    """Reads WS/depth, WS/confidence, WS/cams, WS/images and (optionally) WS/normals."""

    def __init__(self, ws: Workspace, use_normals: bool):
        self.ws, self.use_normals = ws, use_normals
        cams = ws.view_ids()
        self.ids = [v for v in cams if ws.path("depth", f"{view_name(v)}.pfm").exists()]
        missing = sorted(set(cams) - set(self.ids))
        if not self.ids:
            raise GomvsError(f"{ws.path('depth')}: no depth maps (XXXXXXXX.pfm); run `gomvs depth -w {ws.root}` first")
        if missing:
            shown = ", ".join(map(str, missing[:10])) + (" ..." if len(missing) > 10 else "")
            log.warn(f"{len(missing)} of {len(cams)} views have no depth map ({shown}); they are skipped")
        self._warned: set[str] = set()

    def where(self, v):
        return str(self.ws.path("depth", f"{view_name(v)}.pfm"))

    def load(self, v):
        depth = read_depth(self.ws.path("depth", f"{view_name(v)}.pfm"))  # finite, >= 0, one channel
        return depth, self.ws.camera(v), read_image(self.ws.image_path(v))

    def _conf(self, name: str, shape) -> np.ndarray | None:
        p = self.ws.path("confidence", name)
        if not p.exists():
            return None
        c = read_confidence(p)  # in [0, 1]: a stray 1e30 must not reach fused.ply
        if c.shape != shape:
            raise GomvsError(f"{p}: confidence is {c.shape[1]}x{c.shape[0]} but its depth map is {shape[1]}x{shape[0]}; "
                             "rerun `gomvs depth --force`")
        return c

    def confidence(self, v):
        shape = read_pfm_shape(self.ws.path("depth", f"{view_name(v)}.pfm"))
        c = self._conf(f"{view_name(v)}.pfm", shape)
        if c is None and "conf" not in self._warned:
            self._warned.add("conf")
            log.warn(f"{self.ws.path('confidence', view_name(v) + '.pfm')} is missing: views without a confidence "
                     "map are only filtered geometrically")
        stages = [self._conf(f"{view_name(v)}_{k}.pfm", shape) for k in (1, 2, 3)]
        return c, (tuple(stages) if all(s is not None for s in stages) else None)

    def normal(self, v):
        if not self.use_normals:
            return None
        p = find_normal_file(self.ws.path("normals"), v)
        return read_normal(p) if p is not None else None


def read_pfm_shape(path: Path) -> tuple[int, int]:
    """(H, W) from a PFM header without reading the data."""
    with open(path, "rb") as f:
        f.readline()
        dims = f.readline().decode("latin-1")
        while dims.startswith("#"):
            dims = f.readline().decode("latin-1")
    w, h = (int(x) for x in dims.split())
    return h, w


# ---------------------------------------------------------------------------------------- cache
class ViewCache:
    """Views kept in memory for a known access schedule; evicts the view needed furthest ahead
    (Belady), and drops views with no future use at once, so memory is the working set."""

    def __init__(self, loader: Callable[[int], View], schedule: list[list[int]], capacity_bytes: int):
        self.loader, self.capacity = loader, capacity_bytes
        self.uses: dict[int, list[int]] = {}
        for step, vs in enumerate(schedule):
            for v in vs:
                self.uses.setdefault(v, []).append(step)
        self.ptr = {v: 0 for v in self.uses}
        self.entries: dict[int, View] = {}
        self.reads = 0
        self.peak_bytes = 0

    def _next_use(self, v: int, step: int) -> float:
        u, i = self.uses.get(v, []), self.ptr.get(v, 0)
        while i < len(u) and u[i] <= step:
            i += 1
        self.ptr[v] = i
        return u[i] if i < len(u) else float("inf")

    def get(self, v: int, step: int) -> View:
        if v not in self.entries:
            self.entries[v] = self.loader(v)
            self.reads += 1
        return self.entries[v]

    def end_step(self, step: int) -> None:
        """Drop views not needed again, then evict by furthest next use while over capacity."""
        nxt = {v: self._next_use(v, step) for v in self.entries}
        for v in [v for v, n in nxt.items() if n == float("inf")]:
            del self.entries[v]
        size = sum(e.nbytes() for e in self.entries.values())
        self.peak_bytes = max(self.peak_bytes, size)
        for v in sorted(self.entries, key=lambda v: -nxt[v]):
            if size <= self.capacity:
                break
            size -= self.entries.pop(v).nbytes()


def reference_order(ids: list[int], sources: dict[int, list[int]]) -> list[int]:
    """Reverse Cuthill-McKee order of the (symmetrised) pair graph: neighbours are visited close
    together, so the set of views that must stay cached (the graph's bandwidth) stays small."""
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import reverse_cuthill_mckee

    index = {v: i for i, v in enumerate(ids)}
    rows, cols = [], []
    for r, srcs in sources.items():
        for s in srcs:
            rows += [index[r], index[s]]
            cols += [index[s], index[r]]
    g = csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(len(ids), len(ids)))
    return [ids[i] for i in reverse_cuthill_mckee(g, symmetric_mode=True)]


# ---------------------------------------------------------------------------------------- sinks
class MemorySink:
    """Collects chunks in memory (fuse_arrays, tests, benchmarks)."""

    def __init__(self):
        self.chunks: list[dict] = []

    def add(self, chunk: dict) -> None:
        self.chunks.append(chunk)

    def result(self) -> dict:
        keys = ("xyz", "rgb", "normals", "count", "confidence", "view", "pixel")
        if not self.chunks:
            empty = dict(xyz=(0, 3), rgb=(0, 3), normals=(0, 3))
            return {k: np.zeros(empty.get(k, (0,)), np.float32) for k in keys}
        return {k: np.concatenate([c[k] for c in self.chunks]) for k in keys}


class PlySink:
    """Streams the cloud to a binary little-endian PLY (float32 xyz, uchar rgb, float32 normals,
    optional int 'views' and float 'confidence'): the body goes to a side file as views finish and
    the header (which needs the count) is written at close, so memory stays flat. Keeps a random
    subsample for the preview."""

    def __init__(self, path: Path, extras: bool, n_refs: int, preview_points: int = 150_000, seed: int = 0):
        self.path, self.extras = Path(path), extras
        fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1"),
                  ("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
        self.dtype = np.dtype(fields + ([("views", "<i4"), ("confidence", "<f4")] if extras else []))
        self.body = self.path.with_name(f".{self.path.name}.body")
        self.f = open(self.body, "wb")
        self.n = 0
        self.per_chunk = max(1, preview_points // max(n_refs, 1))
        self.rng = np.random.default_rng(seed)
        self.sample: list[tuple[np.ndarray, np.ndarray]] = []

    def add(self, c: dict) -> None:
        rec = np.empty(len(c["xyz"]), self.dtype)
        for i, k in enumerate("xyz"):
            rec[k] = c["xyz"][:, i]
            rec["n" + k] = c["normals"][:, i]
        for i, k in enumerate(("red", "green", "blue")):
            rec[k] = c["rgb"][:, i]
        if self.extras:
            rec["views"], rec["confidence"] = c["count"], c["confidence"]
        self.f.write(rec.tobytes())
        self.n += len(rec)
        pick = self.rng.choice(len(rec), min(len(rec), self.per_chunk), replace=False)
        self.sample.append((c["xyz"][pick], c["rgb"][pick]))

    def close(self) -> None:
        self.f.close()
        types = {"<f4": "float", "u1": "uchar", "<i4": "int"}
        header = ["ply", "format binary_little_endian 1.0", f"element vertex {self.n}"]
        header += [f"property {types[self.dtype[n].str.replace('|', '')]} {n}" for n in self.dtype.names]
        tmp = self.path.with_name(f".{self.path.name}.tmp")
        with open(tmp, "wb") as out, open(self.body, "rb") as body:
            out.write(("\n".join(header + ["end_header"]) + "\n").encode())
            shutil.copyfileobj(body, out, 16 * 2**20)
        os.replace(tmp, self.path)
        self.body.unlink(missing_ok=True)

    def discard(self) -> None:
        self.f.close()
        self.body.unlink(missing_ok=True)
