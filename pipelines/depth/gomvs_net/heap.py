"""Heap policy of the CPU forward: blocks of a few MB and more come straight from the OS.

Why: glibc's malloc raises its mmap threshold to the size of every large block that is freed (up to
32 MB). After the first such free, the forward's volumes and band buffers (1-32 MB each, allocated
and freed layer after layer) come from the heap, where freed pages stay resident and fragment:
at 640x512 that held ~120 MB beyond the live tensors at the peak. A fixed threshold (which also
stops the adjustment) returns each freed volume to the OS. Results are unchanged; the cost is a
page fault per fresh page of a large block.

``GOMVS_MMAP_THRESHOLD`` (bytes) overrides the threshold; 0 leaves glibc's default policy.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os

DEFAULT_THRESHOLD = 4 << 20
M_MMAP_THRESHOLD = -3  # mallopt parameter (malloc.h)

_done = False


def bound_heap() -> bool:
    """Set the mmap threshold once per process (glibc only); True when it was set."""
    global _done
    if _done:
        return False
    _done = True
    try:
        threshold = int(os.environ.get("GOMVS_MMAP_THRESHOLD", DEFAULT_THRESHOLD))
    except ValueError:
        threshold = DEFAULT_THRESHOLD
    if threshold <= 0:
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # not glibc (musl, macOS): keep the platform's policy
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return bool(mallopt(M_MMAP_THRESHOLD, threshold))
