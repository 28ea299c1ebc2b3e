"""The evaluators' per-point loops in eval_kernels.c, compiled on first use and called through ctypes.

Why C: the DTU 0.2 mm reduction is a sequential rule (a point survives only if no point kept
before it is within 0.2 mm); numpy can only reproduce it in rounds over all close pairs, which was
~60 % of a DTU evaluation. ETH3D's beam test visits a few scan points per reconstruction point;
numpy had to materialise every (point, candidate) pair first. As loops both run in one pass.

Built on first use like the depth kernels (pipelines/native_build.py: the system C compiler, into
``$GOMVS_NATIVE_CACHE``, keyed by a hash of source, flags and CPU). No compiler, a failed build or
``GOMVS_NATIVE=0``: :func:`lib` returns None and the numpy paths run instead, with the same results (tests/evaluate run both).
"""

from __future__ import annotations

import ctypes
import os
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
    return lib


def _declare_scan(lib: ctypes.CDLL) -> ctypes.CDLL:
    i64, p, f = ctypes.c_int64, ctypes.c_void_p, ctypes.c_float
    lib.scan_grid.argtypes = [p, i64, f, f, p, p]
    lib.scan_grid.restype = i64
    lib.classify.argtypes = [i64, i64, p, p, f, f, f, f, f, p, p, p, p]
    lib.classify.restype = None
    return lib


_kernels = CKernels(SOURCE, FLAGS, _declare, "eval kernels", "the numpy paths")
_scan_kernels = CKernels(SCAN_SOURCE, FLAGS, _declare_scan, "ETH3D scan kernels", "the numpy paths")


def lib() -> ctypes.CDLL | None:
    """The loaded kernel library, or None where it cannot be built (then the numpy paths run)."""
    return _kernels.lib()


def scan_lib() -> ctypes.CDLL | None:
    """The ETH3D scan kernels (eth3d_kernels.c), or None where they cannot be built."""
    return _scan_kernels.lib() if lib() is not None else None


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
    args = [_ptr(rec), _ptr(M), float(r0), float(tan_div), *map(float, consts), _ptr(grid.pack), _ptr(grid.start),
            _ptr(d2min), _ptr(front)]
    n = len(rec)
    parts = max(1, min(os.cpu_count() or 1, 8)) * 4
    bounds = np.linspace(0, n, parts + 1).astype(np.int64)
    with ThreadPoolExecutor(max_workers=os.cpu_count() or 1) as ex:
        list(ex.map(lambda ab: k.classify(int(ab[0]), int(ab[1]), *args), zip(bounds[:-1], bounds[1:])))
    return True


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
