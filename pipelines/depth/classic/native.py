"""PatchMatch's window cost in C (pm_kernels.c), compiled on first use and called through ctypes.

Why C: the torch path of `patchmatch.plane_cost` is ~12 elementwise passes over an [S,X,N] tensor
per window row (homography, divide, sample, three weighted sums); grid_sample itself is a fifth of
it. One loop per pixel and source keeps every sample in registers. Built by
pipelines/native_build.py (system C compiler, cached by a hash of source, flags and CPU); no
compiler, a failed build or ``GOMVS_NATIVE=0``: :func:`lib` returns None and the torch path runs,
with the same results to float rounding. One thread, like the method (`ClassicConf.threads`).
"""

from __future__ import annotations

import ctypes
from pathlib import Path

from ...native_build import CKernels

SOURCE = Path(__file__).with_name("pm_kernels.c")
# -ffp-contract=off: no FMA contraction, so the roundings are the torch path's
FLAGS = ["-O3", "-march=native", "-ffp-contract=off", "-fno-math-errno", "-fno-trapping-math", "-fPIC", "-shared"]


def _declare(lib: ctypes.CDLL) -> ctypes.CDLL:
    i, p, f = ctypes.c_int, ctypes.c_void_p, ctypes.c_float
    lib.plane_cost.argtypes = [p, i, i, i, i, p, p, p, i, p, p, p, p, p, p, f, p, p, p]
    lib.plane_cost.restype = None
    return lib


_kernels = CKernels(SOURCE, FLAGS, _declare, "PatchMatch kernel", "the torch path")


def lib() -> ctypes.CDLL | None:
    """The loaded kernel library, or None where it cannot be built (then the torch path runs)."""
    return _kernels.lib()


def reset() -> None:
    """Forget the loaded state (tests switch the path with GOMVS_NATIVE)."""
    _kernels.reset()
