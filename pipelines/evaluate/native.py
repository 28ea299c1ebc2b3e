"""The evaluators' per-point loops in eval_kernels.c, compiled on first use and called through ctypes.

Why C: the DTU 0.2 mm reduction is a sequential rule (a point survives only if no point kept
before it is within 0.2 mm); numpy can only reproduce it in rounds over all close pairs, which was
~60 % of a DTU evaluation. ETH3D's beam test visits a few scan points per reconstruction point;
numpy had to materialise every (point, candidate) pair first. As loops both run in one pass.

Built like the depth kernels (pipelines/depth/gomvs_net/native): the system C compiler, into
``$GOMVS_NATIVE_CACHE`` (default ``~/.cache/gomvs/native``) keyed by a hash of source, flags and
CPU. No compiler, a failed build or ``GOMVS_NATIVE=0``: :func:`lib` returns None and the numpy
paths run instead, with the same results (tests/evaluate run both).
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from .. import log

SOURCE = Path(__file__).with_name("eval_kernels.c")
# -ffp-contract=off: no FMA, every float operation rounded on its own as numpy (and the official SSE
# code) round them; no -ffast-math for the same reason.
FLAGS = ["-O3", "-march=native", "-ffp-contract=off", "-fno-math-errno", "-fPIC", "-shared"]

_lib: ctypes.CDLL | None = None
_tried = False


def _cpu_id() -> str:
    try:
        flags = next((ln for ln in Path("/proc/cpuinfo").read_text().splitlines() if ln.startswith("flags")), "")
    except OSError:
        flags = ""
    return platform.machine() + platform.processor() + flags


def _build(cc: str, out: Path) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=out.parent)
    os.close(fd)
    try:
        subprocess.run([cc, *FLAGS, "-o", tmp, str(SOURCE), "-lm"], check=True, capture_output=True, text=True,
                       timeout=120)
        os.replace(tmp, out)  # atomic: a concurrent process sees no file or the whole new one
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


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


def lib() -> ctypes.CDLL | None:
    """The loaded kernel library, or None where it cannot be built (then use the numpy paths)."""
    global _lib, _tried
    if _tried:
        return _lib
    _tried = True
    if os.environ.get("GOMVS_NATIVE", "1") == "0":
        return None
    cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        log.logger.debug("gomvs eval kernels: no C compiler, using the numpy paths")
        return None
    key = hashlib.sha256((SOURCE.read_text() + " ".join(FLAGS) + cc + _cpu_id()).encode()).hexdigest()[:16]
    cache = Path(os.environ.get("GOMVS_NATIVE_CACHE", Path.home() / ".cache" / "gomvs" / "native"))
    so = cache / f"eval_kernels_{key}.so"
    try:
        if not so.exists():
            _build(cc, so)
        _lib = _declare(ctypes.CDLL(str(so)))
    except (OSError, subprocess.SubprocessError) as e:
        detail = getattr(e, "stderr", "") or str(e)
        log.logger.warning("gomvs eval kernels did not build (%s); using the slower numpy paths",
                           detail.strip().splitlines()[-1] if detail.strip() else type(e).__name__)
        _lib = None
    return _lib


def reset() -> None:
    """Forget the loaded state (tests switch the path with GOMVS_NATIVE)."""
    global _lib, _tried
    _lib, _tried = None, False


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
