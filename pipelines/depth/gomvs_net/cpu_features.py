"""Whether this CPU multiplies bf16 in hardware, read without loading torch (the depth key asks it on a
cache hit, which must stay torch-free)."""

from __future__ import annotations

import os
from functools import lru_cache


@lru_cache(maxsize=1)
def _cpu_flags() -> frozenset[str] | None:
    """The kernel's x86 feature flags, or None where /proc/cpuinfo has none (not Linux, not x86)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    return frozenset(line.split(":", 1)[1].split())
    except OSError:
        pass
    return None


def cpu_bf16_native() -> bool:
    """AVX512-BF16 or AMX-BF16 present. ``GOMVS_CPU_BF16=1`` / ``0`` overrides the answer.

    The flags, not oneDNN's own check: that one accepts any AVX-512 CPU with BW/VL/DQ (Skylake),
    where bf16 is emulated and slower than float32 too. Where no flags can be read (macOS, ARM) the
    precision asked for is kept, the behaviour before."""
    env = os.environ.get("GOMVS_CPU_BF16", "")
    if env in ("0", "1"):
        return env == "1"
    flags = _cpu_flags()
    return flags is None or bool({"avx512_bf16", "amx_bf16"} & flags)
