"""Build-on-first-use C kernels, called through ctypes (the depth network's and the evaluators').

A kernel library is compiled with the system C compiler (``$CC``, ``cc`` or ``gcc``) into
``$GOMVS_NATIVE_CACHE`` (default ``~/.cache/gomvs/native``), named by a hash of the source, the
flags, the compiler and this CPU, so a changed file or another machine builds anew. No compiler, a
failed build or ``GOMVS_NATIVE=0``: :meth:`CKernels.lib` returns None and the caller's pure-Python
path runs instead (each caller's tests prove both give the same results).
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
from typing import Callable

from . import log


def _cpu_id() -> str:
    try:
        flags = next((ln for ln in Path("/proc/cpuinfo").read_text().splitlines() if ln.startswith("flags")), "")
    except OSError:
        flags = ""
    return platform.machine() + platform.processor() + flags


def _build(cc: str, source: Path, flags: list[str], out: Path) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=out.parent)
    os.close(fd)
    try:
        subprocess.run([cc, *flags, "-o", tmp, str(source), "-lm"], check=True, capture_output=True, text=True,
                       timeout=300)
        os.replace(tmp, out)  # atomic: a concurrent process sees the old file or the whole new one
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


class CKernels:
    """One C source, built and loaded once per process on first :meth:`lib` call.

    ``declare(lib) -> lib`` sets the argtypes; ``what`` names the kernels and ``fallback`` the path
    that runs without them, for the one log line a failed build gives.
    """

    def __init__(self, source: Path, flags: list[str], declare: Callable[[ctypes.CDLL], ctypes.CDLL],
                 what: str, fallback: str):
        self.source, self.flags, self.declare = Path(source), list(flags), declare
        self.what, self.fallback = what, fallback
        self.reset()

    def reset(self) -> None:
        """Forget the loaded state (tests switch the path with GOMVS_NATIVE)."""
        self._lib: ctypes.CDLL | None = None
        self._tried = False

    def lib(self) -> ctypes.CDLL | None:
        if self._tried:
            return self._lib
        self._tried = True
        if os.environ.get("GOMVS_NATIVE", "1") == "0":
            return None
        cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
        if cc is None:
            log.logger.debug("gomvs %s: no C compiler, using %s", self.what, self.fallback)
            return None
        # the headers beside the source are part of it (#include "x.h"): a changed one builds anew
        text = self.source.read_text() + "".join(h.read_text() for h in sorted(self.source.parent.glob("*.h")))
        key = hashlib.sha256((text + " ".join(self.flags) + cc + _cpu_id()).encode()).hexdigest()
        cache = Path(os.environ.get("GOMVS_NATIVE_CACHE", Path.home() / ".cache" / "gomvs" / "native"))
        so = cache / f"{self.source.stem}_{key[:16]}.so"
        try:
            if not so.exists():
                _build(cc, self.source, self.flags, so)
            self._lib = self.declare(ctypes.CDLL(str(so)))
        except (OSError, subprocess.SubprocessError) as e:
            detail = getattr(e, "stderr", "") or str(e)
            log.logger.warning("gomvs %s did not build (%s); using the slower %s", self.what,
                               detail.strip().splitlines()[-1] if detail.strip() else type(e).__name__,
                               self.fallback.removeprefix("the "))
            self._lib = None
        return self._lib
