"""The training-free method's C kernels, compiled on first use and called through ctypes:
PatchMatch's window cost (pm_kernels.c), the sweep's windowed ZNCC (zncc_kernels.c) and pass 2's
forward-backward round trips (geo_kernels.c), the GCP aggregation (gcp_kernels.c).

Why C: the torch path of `patchmatch.plane_cost` is ~12 elementwise passes over an [S,X,N] tensor
per window row (homography, divide, sample, three weighted sums); grid_sample itself is a fifth of
it. One loop per pixel and source keeps every sample in registers. Built by
pipelines/native_build.py (system C compiler, cached by a hash of source, flags and CPU); no
compiler, a failed build or ``GOMVS_NATIVE=0``: :func:`lib` returns None and the torch path runs,
with the same results to float rounding. One thread, like the method (`ClassicConf.threads`).

Why C for the ZNCC: the torch path box-filters three planes per source and hypothesis with
avg_pool2d and combines them in ~8 more elementwise passes (a third of pass 1's CPU time at
640x480); one pass per plane computes the same floats (zncc_kernels.c).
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


def _declare_zncc(lib: ctypes.CDLL) -> ctypes.CDLL:
    i, li, p, f = ctypes.c_int, ctypes.c_long, ctypes.c_void_p, ctypes.c_float
    lib.zncc_box.argtypes = [p, li, i, i, i, i, p, p, p, i, f, p, p, p]
    lib.zncc_box.restype = None
    lib.best_k_mean.argtypes = [p, i, li, i, p]
    lib.best_k_mean.restype = None
    return lib


_zncc = CKernels(SOURCE.with_name("zncc_kernels.c"), FLAGS, _declare_zncc, "ZNCC kernel", "the torch path")


def lib() -> ctypes.CDLL | None:
    """The loaded kernel library, or None where it cannot be built (then the torch path runs)."""
    return _kernels.lib()


def _declare_geo(lib: ctypes.CDLL) -> ctypes.CDLL:
    i, p, f = ctypes.c_int, ctypes.c_void_p, ctypes.c_float
    lib.round_trip.argtypes = [p, i, i, i, p, p, p, i, i, p, p, f, f, p]
    lib.round_trip.restype = None
    return lib


_geo = CKernels(SOURCE.with_name("geo_kernels.c"), FLAGS, _declare_geo, "round-trip kernel", "the torch path")


def geo_lib() -> ctypes.CDLL | None:
    """The loaded round-trip kernel (geo_kernels.c), or None (then geometric.py's torch path runs)."""
    return _geo.lib()


def _declare_gcp(lib: ctypes.CDLL) -> ctypes.CDLL:
    i, p = ctypes.c_int, ctypes.c_void_p
    lib.gcp_aggregate.argtypes = [p, i, i, i, p, p, p, p, p, i, i, i, p, p]
    lib.gcp_aggregate.restype = None
    return lib


_gcp = CKernels(SOURCE.with_name("gcp_kernels.c"), FLAGS, _declare_gcp, "GCP aggregation kernel", "the torch path")


def gcp_lib() -> ctypes.CDLL | None:
    """The loaded GCP aggregation kernel (gcp_kernels.c), or None (then propagate.py's torch path runs)."""
    return _gcp.lib()


def zncc_lib() -> ctypes.CDLL | None:
    """The loaded ZNCC kernel (zncc_kernels.c), or None (then cost.zncc_volume's torch path runs)."""
    return _zncc.lib()


def reset() -> None:
    """Forget the loaded state (tests switch the path with GOMVS_NATIVE)."""
    _kernels.reset()
    _zncc.reset()
    _geo.reset()
    _gcp.reset()
