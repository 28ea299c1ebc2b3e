"""The evaluators' per-point loops in eval_kernels.c, compiled on first use and called through ctypes.

Why C: the DTU 0.2 mm reduction is a sequential rule (a point survives only if no point kept
before it is within 0.2 mm); numpy can only reproduce it in rounds over all close pairs, which was
~60 % of a DTU evaluation. ETH3D's beam test visits a few scan points per reconstruction point;
numpy had to materialise every (point, candidate) pair first. As loops both run in one pass.

Built on first use like the depth kernels (pipelines/native_build.py: the system C compiler, into
``$GOMVS_NATIVE_CACHE``, keyed by a hash of source, flags and CPU). No compiler, a failed build or
``GOMVS_NATIVE=0``: :func:`lib` returns None and the numpy paths run instead, with the same results
(tests/evaluate run both).
"""

from __future__ import annotations

import ctypes
import os
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from ..native_build import CKernels

SOURCE = Path(__file__).with_name("eval_kernels.c")
SCAN_SOURCE = Path(__file__).with_name("eth3d_kernels.c")
# -ffp-contract=off: no FMA, every float operation rounded on its own as numpy (and the official SSE
# code) round them; no -ffast-math for the same reason.
FLAGS = ["-O3", "-march=native", "-ffp-contract=off", "-fno-math-errno", "-fPIC", "-shared"]


def _declare(lib: ctypes.CDLL) -> ctypes.CDLL:
    i64, p, d, f = ctypes.c_int64, ctypes.c_void_p, ctypes.c_double, ctypes.c_float
    lib.greedy_thin.argtypes = [p, i64, p, d, p]
    lib.greedy_thin.restype = i64
    lib.radix_argsort.argtypes = [p, i64, p]
    lib.radix_argsort.restype = i64
    lib.spatial_order32.argtypes = [p, i64, d, p]
    lib.spatial_order32.restype = i64
    lib.cell_ids.argtypes = [p, i64, f, f, p]
    lib.cell_ids.restype = i64
    lib.accuracy_sweep.argtypes = [i64, p, i64, p, p, i64, p, p]
    lib.accuracy_sweep.restype = i64
    lib.write_vertices.argtypes = [i64, p, i64, p, p, i64, p]
    lib.write_vertices.restype = i64
    lib.eval_release.argtypes, lib.eval_release.restype = [], None
    return lib


def _declare_scan(lib: ctypes.CDLL) -> ctypes.CDLL:
    i64, p, f = ctypes.c_int64, ctypes.c_void_p, ctypes.c_float
    lib.scan_grid.argtypes = [p, i64, f, f, p, p]
    lib.scan_grid.restype = i64
    lib.classify.argtypes = [i64, i64, p, p, f, f, f, f, f, p, p, p, p]
    lib.classify.restype = None
    d = ctypes.c_double
    lib.nn_keys.argtypes = [p, i64, d, p, p, p]
    lib.nn_keys.restype = None
    lib.nn_build.argtypes = [p, i64, p, p, p, p, p, p, p, i64]
    lib.nn_build.restype = i64
    lib.nn_query.argtypes = [i64, i64, p, p, p, p, p, i64, d, p, p, d, p, p]
    lib.nn_query.restype = None
    lib.scan_release.argtypes, lib.scan_release.restype = [], None
    return lib


_kernels = CKernels(SOURCE, FLAGS, _declare, "eval kernels", "the numpy paths")
_scan_kernels = CKernels(SCAN_SOURCE, FLAGS, _declare_scan, "ETH3D scan kernels", "the numpy paths")


def lib() -> ctypes.CDLL | None:
    """The loaded kernel library, or None where it cannot be built (then the numpy paths run)."""
    return _kernels.lib()


def scan_lib() -> ctypes.CDLL | None:
    """The ETH3D scan kernels (eth3d_kernels.c), or None where they cannot be built."""
    return _scan_kernels.lib() if lib() is not None else None


def release() -> None:
    """Free the C work arrays kept for reuse between the kernels' calls (big_alloc.h), if loaded."""
    if _kernels._lib is not None:
        _kernels._lib.eval_release()
    if _scan_kernels._lib is not None:
        _scan_kernels._lib.scan_release()


def reset() -> None:
    """Forget the loaded state (tests switch the path with GOMVS_NATIVE)."""
    _kernels.reset()
    _scan_kernels.reset()


def _ptr(a: np.ndarray) -> int:
    assert a.flags.c_contiguous
    return a.ctypes.data


def greedy_thin(points: np.ndarray, order: np.ndarray, dst: float) -> np.ndarray | None:
    """reducePts_haa's keep-mask [N] bool for points [N,3] walked in ``order`` [N]; None without the
    library (or for a cloud too wide for its cell grid)."""
    k = lib()
    if k is None:
        return None
    p = np.ascontiguousarray(points, np.float64)
    o = np.ascontiguousarray(order, np.int64)
    keep = np.zeros(len(p), np.uint8)
    if k.greedy_thin(_ptr(p), len(p), _ptr(o), float(dst), _ptr(keep)) < 0:
        return None
    return keep.view(bool)


class ScanGrid:
    """A scan filed by its 2048 x 1024 azimuth / inclination cells (eth3d_kernels.c scan_grid):
    ``pack`` [M,8] float32 records (point, direction, norm) a cell's points contiguous, ``start``
    [2048*1024+1]."""

    def __init__(self, q: np.ndarray, ext_az: np.float32, ext_inc: np.float32):
        k = scan_lib()
        q = np.ascontiguousarray(q, np.float32)
        self.pack = np.empty((len(q), 8), np.float32)
        self.start = np.empty(2048 * 1024 + 1, np.int64)
        m = k.scan_grid(_ptr(q), len(q), float(ext_az), float(ext_inc), _ptr(self.pack), _ptr(self.start))
        if m < 0:
            raise MemoryError("ETH3D scan grid")
        self.pack = self.pack[:m]


def classify(rec: np.ndarray, M: np.ndarray, grid: ScanGrid, r0: np.float32, tan_div: np.float32,
             consts: tuple, d2min: np.ndarray, front: np.ndarray) -> bool:
    """ClassifyPoint of every point of ``rec`` [N,3] float32 (global frame) against one scan, in
    place: d2min [N] float32 lowered, front [N] bool raised (see eth3d_kernels.c). ``M`` [12]
    float32: R^T row-major, then R^T (-t); consts: (ext_az, ext_inc, pi) float32. False without the
    library. Runs on every core in small parts (ctypes releases the GIL; the per-point work is
    uneven)."""
    k = scan_lib()
    if k is None:
        return False
    assert rec.dtype == np.float32 and d2min.dtype == np.float32 and front.dtype == np.bool_
    M = np.ascontiguousarray(M, np.float32)
    args = [_ptr(rec), _ptr(M), float(r0), float(tan_div), *map(float, consts), _ptr(grid.pack),
            _ptr(grid.start), _ptr(d2min), _ptr(front)]
    _in_parts(len(rec), lambda lo, hi: k.classify(lo, hi, *args))
    return True


def _in_parts(n: int, call) -> None:
    """call(lo, hi) over [0, n) in small parts on every core (ctypes releases the GIL)."""
    parts = max(1, min(os.cpu_count() or 1, 8)) * 4
    bounds = np.linspace(0, n, parts + 1).astype(np.int64)
    with ThreadPoolExecutor(max_workers=os.cpu_count() or 1) as ex:
        list(ex.map(lambda ab: call(int(ab[0]), int(ab[1])), zip(bounds[:-1], bounds[1:])))


class NearestGrid:
    """Exact nearest-neighbour search among float32 points ``ref`` [N,3] from a hash grid of cubes
    of side ``h`` (eth3d_kernels.c nn_build / nn_query) over the box ``lo`` .. ``hi`` [3]: points
    outside it are left out (the caller's queries cannot reach them); queries may lie anywhere."""

    def __init__(self, ref: np.ndarray, h: float, lo: np.ndarray, hi: np.ndarray):
        k = scan_lib()
        self.h, self.origin = float(h), np.ascontiguousarray(lo, np.float64)
        self.dim = (np.floor((np.asarray(hi, np.float64) - self.origin) / self.h) + 1).astype(np.uint64)
        ref = np.ascontiguousarray(ref, np.float32)
        keys, order = self._keys(ref)
        self.cubes = self._distinct(keys[order])
        self.sorted = np.empty_like(ref)
        self.key = np.empty(self.cubes, np.uint64)
        self.start = np.empty(self.cubes + 1, np.int64)
        self.size = 1 << max(4, int(2 * self.cubes).bit_length())  # at most half full
        self.tab = np.empty(self.size, np.int64)
        k.nn_build(_ptr(ref), len(ref), _ptr(keys), _ptr(order), _ptr(self.dim), _ptr(self.sorted),
                   _ptr(self.key), _ptr(self.start), _ptr(self.tab), self.size)

    def _distinct(self, sorted_keys: np.ndarray) -> int:
        """Occupied cubes among ascending keys (the outside key, one past the last cube, not counted)."""
        inside = sorted_keys[:np.searchsorted(sorted_keys, np.prod(self.dim))]
        return 1 + int(np.count_nonzero(np.diff(inside))) if len(inside) else 0

    def _keys(self, ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        keys = np.empty(len(ref), np.uint64)
        scan_lib().nn_keys(_ptr(ref), len(ref), self.h, _ptr(self.origin), _ptr(self.dim), _ptr(keys))
        return keys, radix_argsort(keys.view(np.int64))

    def counts(self, q: np.ndarray) -> np.ndarray:
        """[M]: how many points share each query's cube (0 for queries outside the box)."""
        q = np.ascontiguousarray(q, np.float32)
        inside = ((q >= self.origin) & (q < self.origin + self.dim * self.h)).all(1)
        keys, _ = self._keys(q[inside])
        at = np.minimum(np.searchsorted(self.key, keys), max(self.cubes - 1, 0))
        out = np.zeros(len(q), np.int64)
        out[inside] = np.where(self.key[at] == keys, self.start[at + 1] - self.start[at], 0)
        return out

    def query(self, q: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
        """(d2 [M] float32: the smallest ((dx^2 + dy^2) + dz^2) in float to a point, exact wherever
        a point lies within ``radius``; far [M] bool: queries with no point in the 27 cubes around
        them, which the caller must search otherwise)."""
        k = scan_lib()
        q = np.ascontiguousarray(q, np.float32)
        d2 = np.full(len(q), np.inf, np.float32)
        far = np.zeros(len(q), np.uint8)
        args = [_ptr(q), _ptr(self.sorted), _ptr(self.key), _ptr(self.start), _ptr(self.tab), self.size,
                self.h, _ptr(self.origin), _ptr(self.dim), float(radius), _ptr(d2), _ptr(far)]
        _in_parts(len(q), lambda lo, hi: k.nn_query(lo, hi, *args))
        return d2, far.view(bool)


def radix_argsort(keys: np.ndarray) -> np.ndarray | None:
    """``np.argsort(keys, kind="stable")`` for non-negative int64 keys [N]; None without the library."""
    k = lib()
    if k is None:
        return None
    keys = np.ascontiguousarray(keys, np.int64)
    order = np.empty(len(keys), np.int64)
    if k.radix_argsort(_ptr(keys), len(keys), _ptr(order)) < 0:
        return None
    return order


def spatial_order32(points: np.ndarray, cell: float) -> np.ndarray | None:
    """A permutation grouping float32 points [N,3] by cubes of side ``cell`` (row-major cube order);
    None without the library or for a cloud too wide for 64-bit cube keys."""
    k = lib()
    if k is None:
        return None
    p = np.ascontiguousarray(points, np.float32)
    order = np.empty(len(p), np.int64)
    return order if k.spatial_order32(_ptr(p), len(p), float(cell), _ptr(order)) == 0 else None


def cell_ids(points: np.ndarray, inv: np.float32, shift: np.float32) -> np.ndarray | None:
    """ETH3D cell ids [N] of float32 points [N,3]: np.unique's inverse of the cells floor(p * inv +
    shift) (eval_kernels.c); None without the library or for coordinates beyond 64-bit keys."""
    k = lib()
    if k is None:
        return None
    p = np.ascontiguousarray(points, np.float32)
    ids = np.empty(len(p), np.int64)
    if k.cell_ids(_ptr(p), len(p), float(inv), float(shift), _ptr(ids)) < 0:
        return None
    return ids


def accuracy_sweep(first_acc: np.ndarray, first_valid: np.ndarray, rec_ids: list[np.ndarray], K: int
                   ) -> tuple[np.ndarray, np.ndarray] | None:
    """(sum of cell ratios [K], number of valid cells [K]) over the grids ``rec_ids`` (see
    eval_kernels.c and eth3d.accuracy_sweep); None without the library."""
    k = lib()
    if k is None:
        return None
    fa = np.ascontiguousarray(first_acc, np.int64)
    fv = np.ascontiguousarray(first_valid, np.int64)
    total, cells = np.zeros(K), np.zeros(K)
    for c in rec_ids:
        c = np.ascontiguousarray(c, np.int64)
        n_cells = int(c.max()) + 1 if len(c) else 0
        if k.accuracy_sweep(len(c), _ptr(c), n_cells, _ptr(fa), _ptr(fv), K, _ptr(total), _ptr(cells)) < 0:
            return None
    return total, cells


def write_vertices(fd: int, xyz: np.ndarray, classes: np.ndarray | None = None,
                   palette: np.ndarray | None = None, rgb: np.ndarray | None = None) -> bool:
    """Write the 15-byte PLY vertex records (x, y, z float32, r, g, b uint8) of ``xyz`` [N,3] float32
    to the open file ``fd``: colours ``palette`` [K,3] uint8 indexed by ``classes`` [N] uint8, or
    ``rgb`` [N,3] uint8. False without the library or on a big-endian host (nothing written then);
    a failed write raises OSError. The GIL is released meanwhile (ctypes)."""
    k = lib()
    if k is None or sys.byteorder != "little":
        return False
    xyz = np.ascontiguousarray(xyz, np.float32)
    if classes is not None:
        classes, palette = np.ascontiguousarray(classes, np.uint8), np.ascontiguousarray(palette, np.uint8)
        assert classes.shape == (len(xyz),) and palette.ndim == 2 and palette.shape[1] == 3
        args = [_ptr(classes), _ptr(palette), len(palette), None]
    else:
        rgb = np.ascontiguousarray(rgb, np.uint8)
        assert rgb.shape == (len(xyz), 3)
        args = [None, None, 0, _ptr(rgb)]
    err = k.write_vertices(fd, _ptr(xyz), len(xyz), *args)
    if err:
        raise OSError(-err, os.strerror(-err))
    return True
