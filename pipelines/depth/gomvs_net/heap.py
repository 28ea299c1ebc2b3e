"""Heap policy of the CPU forward: blocks of a few MB and more come straight from the OS.

Why: glibc's malloc raises its mmap threshold to the size of every large block that is freed (up to
32 MB). After the first such free, the forward's volumes and band buffers (1-32 MB each, allocated
and freed layer after layer) come from the heap, where freed pages stay resident and fragment:
at 640x512 that held ~120 MB beyond the live tensors at the peak. A fixed threshold (which also
stops the adjustment) returns each freed volume to the OS. Results are unchanged; the cost is a
page fault per fresh page of a large block.

``GOMVS_MMAP_THRESHOLD`` (bytes) overrides the threshold; 0 leaves glibc's default policy.

Blocks under the threshold (band buffers, per-layer geometry, the small stages' volumes) still come
from the heap and its per-thread arenas, where freed pages stay resident: after one forward at
640x512 about 70 MB of free heap was resident. :func:`trim` hands those pages back
(``malloc_trim``); the forward calls it between stages, before each stage's U-Net peak.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
from contextlib import contextmanager

DEFAULT_THRESHOLD = 4 << 20
M_TRIM_THRESHOLD = -1  # mallopt parameters (malloc.h)
M_MMAP_THRESHOLD = -3
TRIM_DEFAULT = 128 * 1024  # glibc's M_TRIM_THRESHOLD default
REUSE_MMAP = 32 << 20  # glibc's largest mmap threshold (64-bit)

_done = False
_on = False  # the policy was set (glibc, threshold > 0)
_threshold = DEFAULT_THRESHOLD
_cdll = None
_libc = None


def libc():
    """The C library via ctypes (loaded once; arena.py's madvise uses it too), or None."""
    global _cdll
    if _cdll is None:
        try:
            _cdll = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        except OSError:
            _cdll = False
    return _cdll or None


def _glibc():
    """glibc's malloc controls via ctypes, or None (musl, macOS: keep the platform's policy)."""
    global _libc
    if _libc is None:
        try:
            lib = libc()
            lib.mallopt.argtypes, lib.mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
            lib.malloc_trim.argtypes, lib.malloc_trim.restype = [ctypes.c_size_t], ctypes.c_int
            _libc = lib
        except AttributeError:  # no C library, or one without mallopt / malloc_trim
            _libc = False
    return _libc or None


def bound_heap() -> bool:
    """Set the mmap threshold once per process (glibc only); True when it was set."""
    global _done, _on, _threshold
    if _done:
        return False
    _done = True
    try:
        threshold = int(os.environ.get("GOMVS_MMAP_THRESHOLD", DEFAULT_THRESHOLD))
    except ValueError:
        threshold = DEFAULT_THRESHOLD
    if threshold <= 0:
        return False
    libc = _glibc()
    _on = libc is not None and bool(libc.mallopt(M_MMAP_THRESHOLD, threshold))
    _threshold = threshold
    return _on


@contextmanager
def reuse_freed():
    """Within the block, blocks up to 32 MB come from the heap and freed ones stay there, so the next
    allocation of the same size reuses their pages instead of faulting in fresh ones; at the end the
    policy is restored and the free pages go back to the OS (:func:`trim`).

    For phases far below the forward's memory peak that allocate and free the same sizes over and
    over: the feature net (5 views, 3 passes per layer in bf16) faulted in ~290 MB of fresh pages per
    640x512 forward, a fifth of the forward's minor faults (now ~50 MB). A no-op where the policy
    is off. Cost: a freed block left between live ones is a hole in the heap after the block; glibc
    may serve a later large block from it, which then stays resident when freed until the next
    :func:`trim` (the forward trims before each U-Net): +7 MB at the 640x512 peak."""
    if not _on:
        yield
        return
    libc = _glibc()
    libc.mallopt(M_MMAP_THRESHOLD, REUSE_MMAP)
    libc.mallopt(M_TRIM_THRESHOLD, 1 << 30)
    try:
        yield
    finally:
        libc.mallopt(M_TRIM_THRESHOLD, TRIM_DEFAULT)
        libc.mallopt(M_MMAP_THRESHOLD, _threshold)
        trim()


def trim() -> bool:
    """Return the heap's free pages to the OS (all arenas; a few ms); True when glibc released some.
    A no-op where the heap policy is off (``GOMVS_MMAP_THRESHOLD=0``) or the libc is not glibc."""
    return _on and bool(_glibc().malloc_trim(0))
