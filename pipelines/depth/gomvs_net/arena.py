"""The GCA U-Net's volumes in one buffer per stage, placed from their known shapes and lifetimes.

Why: every GoConv3D output was a fresh volume (10-84 MB at 640x512), and freed volumes go back to
the OS (heap.py keeps the peak low that way), so each layer faulted its output in page by page. The
U-Net's lifetimes are fixed (GCACostRegNet.forward), so its encoder's outputs fit in three regions
whose total is what is live at its peak (conv2: c0, conv1's output and c2, i.e. twice the c0
volume S), and the later, smaller volumes reuse conv1's pages. Lifetimes:

    A [S]      c0 (conv0) ... written over by conv11 (its skip sum), read by prob
    B [S/2]    t1 (conv1), then t3 (conv3) and c4 (conv4) side by side, then t5 (conv5) and x6 (conv6)
               in t3's part (t3 is dead once c4 exists); conv7 writes its sum over c4
    C [S/2]    c2 (conv2), written over by conv9

Once conv9 has read c4, region B is dead and its pages go back to the OS (VolumeArena.discard); so
do C's once conv11 has read conv9's sum, so the memory in use never exceeds what freeing each volume
gave. The buffer is released after each stage: held through the next stage's warping, it raised the
forward's peak (640x512 bf16: 563 -> 686 MB). Only the fast C path (eval, CPU) writes into it; the
logits and everything leaving the U-Net are separate tensors.
"""

from __future__ import annotations

import ctypes
import mmap
from math import prod

import torch
from torch import Tensor

from . import heap

MADV_DONTNEED = 4  # sys/mman.h (Linux)
_libc = None


def _madvise():
    """madvise via ctypes (the C library heap.py loads), or None."""
    global _libc
    if _libc is None:
        try:
            lib = heap.libc()
            lib.madvise.argtypes, lib.madvise.restype = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int], ctypes.c_int
            _libc = lib
        except AttributeError:  # no C library, or one without madvise
            _libc = False
    return _libc.madvise if _libc else None


class VolumeArena:
    """One float32 buffer, grown on demand (the old one freed first) and handed out as views."""

    def __init__(self):
        self._buf: Tensor | None = None

    def discard(self, view: Tensor) -> None:
        """Give the pages of a dead region back to the OS now (its contents become undefined; the
        next write faults them in again), so a region that is no longer live does not hold memory
        while the U-Net's last layers run (the peak stays that of freeing each volume)."""
        madvise = _madvise()
        if madvise is None or view.numel() == 0:
            return
        page = mmap.PAGESIZE
        lo = -(-view.data_ptr() // page) * page
        hi = (view.data_ptr() + view.numel() * view.element_size()) // page * page
        if hi > lo:
            madvise(lo, hi - lo, MADV_DONTNEED)

    def flat(self, n: int) -> Tensor:
        """A float32 view of n elements (contents undefined); earlier views may alias it."""
        if self._buf is None or self._buf.numel() < n:
            self._buf = None  # the smaller buffer's pages go back before the larger one is touched
            self._buf = torch.empty(n, dtype=torch.float32)
        return self._buf[:n]

    def release(self) -> None:
        self._buf = None


def unet_slots(arena: VolumeArena, shapes: dict[str, tuple[int, ...]]) -> dict[str, Tensor]:
    """Physical output buffers for the U-Net's encoder layers c0, t1, c2, t3, c4, t5, x6 (their
    [B,h',w',D,C_out] shapes in ``shapes``), laid out as the module docstring says: views that alias
    each other only where one volume is dead before the other is written."""
    n = {k: prod(s) for k, s in shapes.items()}
    part = max(n["t3"], n["t5"] + n["x6"])  # t3, later t5 + x6, before c4
    region_b = max(n["t1"], part + n["c4"])
    a0, b0 = 0, n["c0"]
    c_0 = b0 + region_b
    buf = arena.flat(c_0 + n["c2"])
    at = {"c0": a0, "t1": b0, "c2": c_0, "t3": b0, "c4": b0 + part, "t5": b0, "x6": b0 + n["t5"]}
    slots = {k: buf[o:o + n[k]].view(shapes[k]) for k, o in at.items()}
    slots["B"], slots["C"] = buf[b0:c_0], buf[c_0:]  # the regions, for VolumeArena.discard
    return slots
