"""Micro-benchmark of one GoConv3D core (GCP + aggregation conv) per implementation.

Usage:
    python benchmarks/bench_gcp.py            # the default layer shapes, fp32 and bf16, best of 3

Implementations (all compute the same operator, gomvs.md 1.7):
- ``reference``: official formulation, one 5-D grid_sample + conv3d on the materialised 9x tensor.
- ``gather``: the earlier banded path (gcp.gcp_conv: row gather + conv3d in 64M-element bands).
- ``fast``: gcp_fast.gcp_conv_fast (pixel-major pair-row gather, cache-sized bands, GEMM).
- ``native``: gcp_fast.gcp_conv_native, what the network runs on CPU: the C gather
  (native/gcp_kernels.c) + torch GEMM per band on one worker per thread (thin layers, C = 1 or
  one output channel, multiplied inside the gather); "-" where the C kernels did not build.

Timings on a shared CPU are noisy: run it on an idle machine, and compare rows of one run only.
Under CPU contention set OMP_WAIT_POLICY=PASSIVE (the fast path runs many short parallel regions).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("GOMP_SPINCOUNT", "10000")  # before torch loads: see gomvs_cli/__init__.py

import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from pipelines.depth.gomvs_net import gcp, gcp_fast  # noqa: E402

# (name, C_in, C_out, D, h, w, stride): U-Net layers of the 640x512 forward pass.
LAYERS = [
    ("stage3 conv0 (C=1)", 1, 8, 8, 512, 640, 1),
    ("stage2 conv2 (s1)", 16, 16, 32, 128, 160, 1),
    ("stage2 C8 D32 128x160", 8, 8, 32, 128, 160, 1),
    ("stage2 conv1 (s2)", 8, 16, 32, 256, 320, 2),
    ("stage2 prob", 8, 1, 32, 256, 320, 1),
    ("stage3 prob", 8, 1, 8, 512, 640, 1),
]


def inputs(c: int, d: int, h: int, w: int, dtype: torch.dtype, seed: int = 0):
    """Random volume; per-pixel linear hypotheses around z = 5 with a jitter; slanted random normals."""
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(1, c, d, h, w, generator=g).to(dtype)
    k = torch.arange(d, dtype=torch.float32)[:, None, None]
    hyp = (5 + 0.02 * k + 0.1 * torch.rand(1, h, w, generator=g))[None]
    n = torch.randn(1, 3, h, w, generator=g)
    n[:, 2] = -3
    K = torch.tensor([[[0.9 * w, 0, w / 2], [0, 0.9 * w, h / 2], [0, 0, 1]]])
    return x, hyp, n, K


def best(fn, repeat: int) -> float:
    t_best = float("inf")
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        t_best = min(t_best, time.perf_counter() - t)
    return t_best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeat", type=int, default=3, help="runs per cell (best reported)")
    ap.add_argument("--no-reference", action="store_true", help="skip the (slow, memory-hungry) reference")
    a = ap.parse_args()
    print(f"# torch {torch.__version__}, {torch.get_num_threads()} threads, "
          f"cpu capability {torch.backends.cpu.get_cpu_capability()}")
    print("| layer | dtype | reference s | gather s | fast s | native s | fast vs reference | native vs "
          "reference | native vs gather | max abs(fast - gather) | max abs(native - gather) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for name, c, co, d, h, w, s in LAYERS:
        for dtype in (torch.float32, torch.bfloat16):
            print(row(name, c, co, d, h, w, s, dtype, a.repeat, not a.no_reference), flush=True)


def row(name: str, c: int, co: int, d: int, h: int, w: int, s: int, dtype: torch.dtype, repeat: int,
        with_reference: bool) -> str:
    """Time the three implementations on one layer shape; one markdown table row."""
    x, hyp, n, K = inputs(c, d, h, w, dtype)
    weight = (torch.randn(co, c * 9, 3, 1, 1) / (27 * c) ** 0.5).to(dtype)
    with torch.inference_mode():
        def ref():
            return F.conv3d(gcp.gcp_sample_reference(x, hyp, n, K, s), weight, padding=(1, 0, 0))

        def gather():
            return gcp.gcp_conv(x, hyp, n, K, weight, s, channels_last=dtype != torch.float32)

        def fast():
            return gcp_fast.to_logical(gcp_fast.gcp_conv_fast(x, hyp, n, K, weight, s))

        def c_path():
            return gcp_fast.to_logical(gcp_fast.gcp_conv_native(x, hyp, n, K, weight, s))

        t_ref = best(ref, repeat) if with_reference else float("nan")
        t_gather, t_fast = best(gather, repeat), best(fast, repeat)
        want = gather().float()
        err = (fast().float() - want).abs().max().item()
        has_c = gcp_fast.native_applies(x, weight)
        t_c = best(c_path, repeat) if has_c else float("nan")
        err_c = (c_path() - want).abs().max().item() if has_c else float("nan")
    return (f"| {name} | {str(dtype).replace('torch.', '')} | {t_ref:.3f} | {t_gather:.3f} | {t_fast:.3f} | "
            f"{t_c:.3f} | {t_ref / t_fast:.2f}x | {t_ref / t_c:.2f}x | {t_gather / t_c:.2f}x | {err:.1e} | "
            f"{err_c:.1e} |")

if __name__ == "__main__":
    main()
