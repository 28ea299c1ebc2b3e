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
# -ffp-contract=off: no FMA, every float operation rounded on its own as numpy (and the official SSE
# code) round them; no -ffast-math for the same reason.
FLAGS = ["-O3", "-march=native", "-ffp-contract=off", "-fno-math-errno", "-fPIC", "-shared"]


def _declare(lib: ctypes.CDLL) -> ctypes.CDLL:
    i64, p, d = ctypes.c_int64, ctypes.c_void_p, ctypes.c_double
    lib.greedy_thin.argtypes = [p, i64, p, d, p]
    lib.greedy_thin.restype = i64
    lib.beam_hits.argtypes = [i64, i64] + [p] * 14
    lib.beam_hits.restype = None
    lib.dense_ids.argtypes = [p, i64, p, p]
    lib.dense_ids.restype = i64
    lib.accuracy_sweep.argtypes = [i64, p, i64, p, p, i64, p, p]
    lib.accuracy_sweep.restype = i64
    return lib


_kernels = CKernels(SOURCE, FLAGS, _declare, "eval kernels", "the numpy paths")


def lib() -> ctypes.CDLL | None:
    """The loaded kernel library, or None where it cannot be built (then the numpy paths run)."""
    return _kernels.lib()


def reset() -> None:
    """Forget the loaded state (tests switch the path with GOMVS_NATIVE)."""
    _kernels.reset()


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


def beam_hits(p: np.ndarray, beam2: np.ndarray, ok: np.ndarray, box: tuple, scan: dict) -> tuple | None:
    """ClassifyPoint over the grid cells of each point's box (see eval_kernels.c): (d2min [N] float32,
    front [N] bool), or None without the library. Runs on every core: ctypes releases the GIL."""
    k = lib()
    if k is None:
        return None
    n = len(p)
    p = np.ascontiguousarray(p, np.float32)
    beam2 = np.ascontiguousarray(beam2, np.float32)
    ok = np.ascontiguousarray(ok, np.uint8)
    box = [np.ascontiguousarray(b, np.int64) for b in box]
    arrays = [np.ascontiguousarray(scan[key], dt) for key, dt in
              (("q", np.float32), ("qdir", np.float32), ("qn", np.float32), ("order", np.int64), ("start", np.int64))]
    d2min = np.full(n, np.inf, np.float32)
    front = np.zeros(n, np.uint8)
    args = [_ptr(a) for a in (p, beam2, ok, *box, *arrays, d2min, front)]
    parts = max(1, min(os.cpu_count() or 1, 8)) * 4  # small parts even out the uneven per-point work
    bounds = np.linspace(0, n, parts + 1).astype(np.int64)
    with ThreadPoolExecutor(max_workers=os.cpu_count() or 1) as ex:
        list(ex.map(lambda ab: k.beam_hits(int(ab[0]), int(ab[1]), *args), zip(bounds[:-1], bounds[1:])))
    return d2min, front.view(bool)


def unique_inverse(keys: np.ndarray) -> np.ndarray | None:
    """``np.unique(keys, return_inverse=True)[1]`` for int64 keys [N]: a hash pass, then a sort of the
    distinct keys only; None without the library."""
    k = lib()
    if k is None:
        return None
    keys = np.ascontiguousarray(keys, np.int64)
    ids = np.empty(len(keys), np.int64)
    uniq = np.empty(len(keys), np.int64)
    m = k.dense_ids(_ptr(keys), len(keys), _ptr(ids), _ptr(uniq))
    if m < 0:
        return None
    rank = np.empty(m, np.int64)
    rank[np.argsort(uniq[:m])] = np.arange(m)
    return rank[ids]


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
