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

HERE = Path(__file__).parent
# -ffp-contract=off: no FMA contraction, so the roundings are the torch path's
FLAGS = ["-O3", "-march=native", "-ffp-contract=off", "-fno-math-errno", "-fno-trapping-math", "-fPIC", "-shared"]


def _kernels(file: str, what: str, signatures: dict) -> CKernels:
    """One C file's kernels: ``signatures`` maps each function to its ctypes argument types (all
    return void); built on first use by native_build.CKernels."""
    def declare(lib: ctypes.CDLL) -> ctypes.CDLL:
        for name, argtypes in signatures.items():
            fn = getattr(lib, name)
            fn.argtypes, fn.restype = argtypes, None
        return lib

    return CKernels(HERE / file, FLAGS, declare, what, "the torch path")


_i, _li, _p, _f = ctypes.c_int, ctypes.c_long, ctypes.c_void_p, ctypes.c_float
_pm = _kernels("pm_kernels.c", "PatchMatch kernel",
               {"plane_cost": [_p, _i, _i, _i, _i, _p, _p, _p, _i, _p, _p, _p, _p, _p, _p, _f, _p, _p, _p]})
_zncc = _kernels("zncc_kernels.c", "ZNCC kernel",
                 {"zncc_box": [_p, _li, _i, _i, _i, _i, _p, _p, _p, _i, _f, _p, _p, _p],
                  "best_k_mean": [_p, _i, _li, _i, _p]})
_geo = _kernels("geo_kernels.c", "round-trip kernel",
                {"round_trip": [_p, _i, _i, _i, _p, _p, _p, _i, _i, _p, _p, _f, _f, _p]})
_gcp = _kernels("gcp_kernels.c", "GCP aggregation kernel",
                {"gcp_aggregate": [_p, _i, _i, _i, _p, _p, _p, _p, _p, _i, _i, _i, _p, _p]})


def lib() -> ctypes.CDLL | None:
    """The loaded PatchMatch kernel (pm_kernels.c), or None where it cannot be built (then the torch path runs)."""
    return _pm.lib()


def zncc_lib() -> ctypes.CDLL | None:
    """The loaded ZNCC kernel (zncc_kernels.c), or None (then cost.zncc_volume's torch path runs)."""
    return _zncc.lib()


def geo_lib() -> ctypes.CDLL | None:
    """The loaded round-trip kernel (geo_kernels.c), or None (then geometric.py's torch path runs)."""
    return _geo.lib()


def gcp_lib() -> ctypes.CDLL | None:
    """The loaded GCP aggregation kernel (gcp_kernels.c), or None (then propagate.py's torch path runs)."""
    return _gcp.lib()


def reset() -> None:
    """Forget the loaded state (tests switch the path with GOMVS_NATIVE)."""
    for k in (_pm, _zncc, _geo, _gcp):
        k.reset()
