"""Per-part timing of the GoMVS forward (benchmarks/bench_gomvs.py prints it), off unless started.

Parts: ``feature`` (FPN), ``warping`` (homography warping + similarity + view weights),
``gathers`` (GCP index + depth interpolation), ``convs`` (the aggregation GEMMs / 3-D convolutions),
``regularisation`` (the rest of the GCA U-Nets: geometry, epilogues, skips, softmax, WTA) and
``upsampling`` (next-stage hypotheses, normals and view weights resized). Each part accumulates
wall seconds, CPU seconds (all threads of the process; on a shared machine the steadier figure)
and the work done (FLOPs or bytes moved), so a rate can be printed beside it. Within a GoConv3D
the bands run on several workers; the layer's wall and CPU time are split between gathers, GEMMs
and epilogue in proportion to the workers' own CPU time in each.
"""

from __future__ import annotations

import time
from contextlib import contextmanager

PARTS = ("feature", "warping", "gathers", "convs", "regularisation", "upsampling")

_acc: dict[str, list[float]] | None = None  # part -> [seconds, flops, bytes, cpu seconds]; None = off
# Per U-Net layer (label "conv0 D8 640x512"): [wall, cpu, gather cpu, GEMM cpu, epilogue cpu, GEMM FLOPs]
_layers: dict[str, list[float]] = {}
_last_layers: dict[str, dict[str, float]] = {}
LAYER_FIELDS = ("seconds", "cpu_seconds", "gather_cpu", "gemm_cpu", "epilogue_cpu", "flops")


def start() -> None:
    global _acc
    _acc = {p: [0.0, 0.0, 0.0, 0.0] for p in PARTS}
    _layers.clear()


def stop() -> dict[str, dict[str, float]]:
    """Stop and return {part: {"seconds", "flops", "bytes", "cpu_seconds"}} (per layer: :func:`layers`)."""
    global _acc, _last_layers
    _last_layers = {k: dict(zip(LAYER_FIELDS, v)) for k, v in _layers.items()}
    _layers.clear()
    acc, _acc = _acc or {}, None
    return {p: {"seconds": v[0], "flops": v[1], "bytes": v[2], "cpu_seconds": v[3]} for p, v in acc.items()}


def enabled() -> bool:
    return _acc is not None


def layer(label: str, seconds: float, cpu: float, gather: float, gemm: float, epilogue: float, flops: float) -> None:
    """Add one GoConv3D call to the per-layer table (its band phase: wall, CPU of all threads, the CPU
    split between gather, GEMM and epilogue, the GEMM's FLOPs)."""
    if _acc is not None:
        v = _layers.setdefault(label, [0.0] * len(LAYER_FIELDS))
        for i, x in enumerate((seconds, cpu, gather, gemm, epilogue, flops)):
            v[i] += x


def layers() -> dict[str, dict[str, float]]:
    """The per-layer table of the last :func:`stop`ped run: {label: {LAYER_FIELDS}}."""
    return dict(_last_layers)


def add(part: str, seconds: float, flops: float = 0.0, nbytes: float = 0.0, cpu: float = 0.0) -> None:
    if _acc is not None:
        v = _acc[part]
        v[0] += seconds
        v[1] += flops
        v[2] += nbytes
        v[3] += cpu


@contextmanager
def section(part: str, flops: float = 0.0, nbytes: float = 0.0, within: str | None = None):
    """Time the block as ``part`` (nothing when profiling is off); ``within``: a part whose section
    encloses this one, so its time is taken out of that part."""
    if _acc is None:
        yield
        return
    t, c = time.perf_counter(), time.process_time()
    try:
        yield
    finally:
        dt, dc = time.perf_counter() - t, time.process_time() - c
        add(part, dt, flops, nbytes, dc)
        if within:
            add(within, -dt, cpu=-dc)


@contextmanager
def conv_flops(module, part: str):
    """Time ``module``'s forward as ``part`` and credit it the FLOPs of its Conv2d/Conv3d layers."""
    if _acc is None:
        yield
        return
    import torch.nn as nn

    flops = [0.0]

    def hook(m, inp, out):
        k = 1
        for s in m.kernel_size:
            k *= s
        flops[0] += 2.0 * out.numel() * (m.in_channels // m.groups) * k

    hooks = [m.register_forward_hook(hook) for m in module.modules() if isinstance(m, (nn.Conv2d, nn.Conv3d))]
    t, c = time.perf_counter(), time.process_time()
    try:
        yield
    finally:
        for h in hooks:
            h.remove()
        add(part, time.perf_counter() - t, flops[0], cpu=time.process_time() - c)
