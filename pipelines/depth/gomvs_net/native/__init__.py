"""The GoConv3D CPU kernels in gcp_kernels.c, compiled on first use and called through ctypes.

Why C: the GCP gather is ~15 elementwise torch passes over a 9x tensor (index, clamp, floor,
integer rows, gather, lerp) and the aggregation epilogue 5 more; as two loops they run in one pass
while the band is in cache. The matrix multiply in between stays in torch (MKL / oneDNN AMX).

The library is built with the system C compiler (``cc``, gcc here) into
``$GOMVS_NATIVE_CACHE`` (default ``~/.cache/gomvs/native``), keyed by a hash of the source, the
flags and this CPU, and linked against the OpenMP runtime torch already loaded (same soname, so one
thread pool). No compiler, a failed build or ``GOMVS_NATIVE=0``: :func:`lib` returns None and the
torch path (gcp_fast) runs instead, with the same results.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
from pathlib import Path

from .... import log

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
                       timeout=300)
        os.replace(tmp, out)  # atomic: a concurrent process sees the old file or the whole new one
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _declare(lib: ctypes.CDLL) -> ctypes.CDLL:
    i, p = ctypes.c_int, ctypes.c_void_p
    f = ctypes.c_float
    lib.gcp_gather.argtypes = [p, i, i, i, i, i, p, p, f, f, f, f, i, i, i, i, i, p, i, i, p, p, i]
    lib.gcp_gather.restype = None
    lib.gcp_epilogue.argtypes = [p, i, i, i, i, i, i, p, p, i, i, p, p, i, i]
    lib.gcp_epilogue.restype = None
    lib.warp_similarity.argtypes = [p, p, i, i, i, p, p, p, i, p, i]
    lib.warp_similarity.restype = None
    lib.pixelwise_weight.argtypes = [p, i, ctypes.c_long, i, i, p, p, p, p, p, p, p, f, p, i]
    lib.pixelwise_weight.restype = None
    return lib


def lib() -> ctypes.CDLL | None:
    """The loaded kernel library, or None where it cannot be built (then use the torch path)."""
    global _lib, _tried
    if _tried:
        return _lib
    _tried = True
    if os.environ.get("GOMVS_NATIVE", "1") == "0":
        return None
    cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        log.logger.debug("gomvs native kernels: no C compiler, using the torch path")
        return None
    key = hashlib.sha256((SOURCE.read_text() + " ".join(FLAGS) + cc + _cpu_id()).encode()).hexdigest()[:16]
    cache = Path(os.environ.get("GOMVS_NATIVE_CACHE", Path.home() / ".cache" / "gomvs" / "native"))
    so = cache / f"gcp_kernels_{key}.so"
    try:
        if not so.exists():
            _build(cc, so)
        _lib = _declare(ctypes.CDLL(str(so)))
    except (OSError, subprocess.SubprocessError) as e:
        detail = getattr(e, "stderr", "") or str(e)
        log.logger.warning("gomvs native kernels did not build (%s); using the slower torch path",
                           detail.strip().splitlines()[-1] if detail.strip() else type(e).__name__)
        _lib = None
    return _lib


def reset() -> None:
    """Forget the loaded state (tests switch the path with GOMVS_NATIVE)."""
    global _lib, _tried
    _lib, _tried = None, False
