"""The GoConv3D CPU kernels in gcp_kernels.c, compiled on first use and called through ctypes.

Why C: the GCP gather is ~15 elementwise torch passes over a 9x tensor (index, clamp, floor,
integer rows, gather, lerp) and the aggregation epilogue 5 more; as two loops they run in one pass
while the band is in cache. The matrix multiply in between stays in torch (MKL / oneDNN AMX).

The library is built on first use by pipelines/native_build.py (the system C compiler, into
``$GOMVS_NATIVE_CACHE``, keyed by a hash of the source, the flags and this CPU), and
linked against the OpenMP runtime torch already loaded (same soname, so one thread pool). No compiler, a failed build or ``GOMVS_NATIVE=0``: :func:`lib` returns None and the
torch path (gcp_fast) runs instead, with the same results.
"""

from __future__ import annotations

import ctypes
from pathlib import Path

from ....native_build import CKernels

SOURCE = Path(__file__).with_name("gcp_kernels.c")
# -ffp-contract=off: no FMA contraction, so every rounding is the torch path's (the GCP index divides
# by the hypothesis step and amplifies differences). -fno-trapping-math: lets the index loop's selects
# and floorf vectorise (no FP traps are ever enabled; every value stays the same). -march=native: built
# on the machine that runs it.
FLAGS = ["-O3", "-march=native", "-ffp-contract=off", "-fno-math-errno", "-fno-trapping-math", "-fopenmp",
         "-fPIC", "-shared"]
MAX_C = 256  # fixed-size per-thread rows in the kernels
MAX_CO = 1024
MAX_D = 1024
MAX_DIRECT = 8192  # D*9*C of a layer the gather multiplies itself (direct mode)


def _declare(lib: ctypes.CDLL) -> ctypes.CDLL:
    i, p = ctypes.c_int, ctypes.c_void_p
    f = ctypes.c_float
    lib.gcp_gather.argtypes = [p, i, i, i, i, i, p, p, f, f, f, f, i, i, i, i, i, p, i, i, p, p, i, p, p, i, i, p, p]
    lib.gcp_gather.restype = None
    lib.gcp_epilogue.argtypes = [p, i, i, i, i, i, i, p, p, i, i, p, p, i, i]
    lib.gcp_epilogue.restype = None
    lib.warp_cost.argtypes = [p, i, p, i, i, i, i, p, p, p, i, p, p, i]
    lib.warp_cost.restype = None
    lib.pixelwise_weight.argtypes = [p, i, ctypes.c_long, i, i, p, p, p, p, p, p, p, f, p, i]
    lib.pixelwise_weight.restype = None
    lib.gcp_layer.argtypes = [p, i, i, i, i, i, p, p, i, i, i, p, i, i, p, i, p, p, p, p, p, i, i, p, p, i, p]
    lib.gcp_layer.restype = None
    return lib


_kernels = CKernels(SOURCE, FLAGS, _declare, "native kernels", "the torch path")


def lib() -> ctypes.CDLL | None:
    """The loaded kernel library, or None where it cannot be built (then the torch path runs)."""
    return _kernels.lib()


_sgemm: list = []


def sgemm() -> int | None:
    """Address of the BLAS ``sgemm_`` that torch's float32 torch.mm calls (MKL in torch's x86 builds),
    for gcp_layer's GEMMs; None where torch has no MKL or does not export it (then the layer's bands
    run from Python with torch.mm). Called one thread per band, as torch.mm is, it gives torch.mm's
    bits (tests/depth/test_gcp_fast.py checks the whole layer against the Python loop)."""
    if not _sgemm:
        addr = None
        try:
            import torch

            if torch.backends.mkl.is_available():
                so = Path(torch.__file__).parent / "lib" / "libtorch_cpu.so"
                addr = ctypes.cast(ctypes.CDLL(str(so)).sgemm_, ctypes.c_void_p).value
        except (OSError, AttributeError):  # another platform's library name, or no such symbol
            addr = None
        _sgemm.append(addr)
    return _sgemm[0]


def reset() -> None:
    """Forget the loaded state (tests switch the path with GOMVS_NATIVE)."""
    _kernels.reset()
