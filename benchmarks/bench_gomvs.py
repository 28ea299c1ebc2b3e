"""GoMVS forward pass: seconds per view and peak memory, ours vs an official-style reference path.

Usage:
    python benchmarks/bench_gomvs.py                       # 640x512 and 1152x864, 5 views
    python benchmarks/bench_gomvs.py --sizes 640x512 --configs official,fp32,bf16

Configs (each runs in a fresh subprocess, so peak memory is that config's own):
- ``official``: the release's formulation: one materialised 5-D grid_sample per GoConv3D
  (the 9x tensor for the whole volume), un-chunked warping, fp32, contiguous layout.
- ``fp32``: our default fp32 path (banded gather + conv, chunked warping).
- ``bf16``: bf16 weights/activations with channels_last_3d (oneDNN AMX on CPU), geometry in fp32.
- ``fp16``: CUDA only.
On CUDA (auto-detected, or --device cuda) the same configs report GPU time and peak GPU memory.

Weights: the golden random checkpoint (reference/golden) when present, else random init. The
scene is a synthetic textured slanted plane seen by 5 cameras, so matching is meaningful. Depth
agreement is reported against the ``official`` config at the same size: "same" = equal within
1e-4 relative, "<=1 step" = within one final hypothesis step.
"""

from __future__ import annotations

import os

os.environ.setdefault("GOMP_SPINCOUNT", "10000")  # before torch loads: see gomvs_cli/__init__.py

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
GOLDEN = Path(os.environ.get("GOMVS_SHARED", REPO.parent / "shared")) / "reference" / "golden" / "gomvs_random.ckpt"


def synthetic_scene(w: int, h: int, views: int = 5, seed: int = 0):
    """A textured plane z = 5 + 0.3 x seen by cameras on a small arc: imgs [1,V,3,H,W], extrinsics, K, normal."""
    import cv2

    rng = np.random.default_rng(seed)
    tex = cv2.GaussianBlur(rng.random((1024, 1024, 3)).astype(np.float32), (0, 0), 2.0)
    tex = (tex - tex.min()) / (tex.max() - tex.min())
    f = 0.9 * w
    K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1]], np.float64)
    n_world = np.array([0.3, 0.0, -1.0]) / np.linalg.norm([0.3, 0.0, -1.0])  # plane: n.X = -5/|.|
    c_plane = -5.0 / np.linalg.norm([0.3, 0.0, -1.0])
    # Texture coordinates: plane point (X, Y) -> texel (X, Y) * 200 + 512.
    exts, imgs = [], []
    for i in range(views):
        ang = np.deg2rad((i - (views - 1) / 2) * 4.0)
        R = np.array([[np.cos(ang), 0, -np.sin(ang)], [0, 1, 0], [np.sin(ang), 0, np.cos(ang)]])
        t = np.array([0.3 * (i - (views - 1) / 2), 0.05 * i, 0.0])
        E = np.eye(4)
        E[:3, :3], E[:3, 3] = R, t
        exts.append(E)
        # Pixel -> world ray -> plane point -> texel: a homography for cv2.remap.
        ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
        rays = np.linalg.inv(K) @ np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)])
        dirs = R.T @ rays
        centre = -R.T @ t
        s = (c_plane - n_world @ centre) / (n_world @ dirs)
        X = centre[:, None] + dirs * s
        mx = (X[0] * 200 + 512).reshape(h, w).astype(np.float32)
        my = (X[1] * 200 + 512).reshape(h, w).astype(np.float32)
        imgs.append(cv2.remap(tex, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT))
    imgs = torch.from_numpy(np.stack(imgs)).permute(0, 3, 1, 2)[None].float()
    ext = torch.from_numpy(np.stack(exts))[None].float()
    Kt = torch.from_numpy(K).float().expand(1, views, 3, 3)
    n_cam = torch.tensor(exts[0][:3, :3] @ n_world, dtype=torch.float32).view(1, 3, 1, 1).expand(1, 3, h, w)
    dv = torch.from_numpy(np.arange(3.5, 3.5 + 0.02 * 191.5, 0.02).astype(np.float32))[None]
    return imgs, ext, Kt, dv, n_cam.contiguous()


def build(config: str, device: torch.device):
    from pipelines.depth.gomvs_net import GoMVS, load_gomvs

    model = load_gomvs(GOLDEN) if GOLDEN.exists() else GoMVS().eval()
    dtype = {"official": torch.float32, "fp32": torch.float32, "bf16": torch.bfloat16, "fp16": torch.float16}[config]
    if config == "official":
        model.configure(impl="reference", max_elems=None, channels_last=False, dtype=dtype)
    else:
        model.configure(impl="banded", channels_last=dtype != torch.float32, dtype=dtype)
    return model.to(device)


def one(config: str, size: str, device: str, views: int, repeat: int, out: str | None) -> dict:
    """Run one config in this process and return its figures (peak RSS / GPU memory included)."""
    from pipelines.depth.gomvs_net import stage_projections

    dev = torch.device(device)
    w, h = (int(v) for v in size.split("x"))
    imgs, ext, K, dv, normal = synthetic_scene(w, h, views)
    model = build(config, dev)
    args = (imgs.to(dev), {k: p.to(dev) for k, p in stage_projections(ext, K).items()}, dv.to(dev), normal.to(dev))
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    if dev.type == "cuda":
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
    times = []
    with torch.inference_mode():
        for _ in range(repeat):
            t = time.perf_counter()
            res = model(*args)
            if dev.type == "cuda":
                torch.cuda.synchronize()
            times.append(time.perf_counter() - t)
    fig = {"config": config, "size": size, "device": device, "threads": torch.get_num_threads(),
           "seconds": min(times), "seconds_first": times[0],
           "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, "rss_before_mb": rss0}
    if dev.type == "cuda":
        fig["peak_gpu_mb"] = torch.cuda.max_memory_allocated() / 2**20
    if out:
        d = res["depth"][0].float().cpu().numpy()
        step = float((res["stage3"]["depth_values"][0, 1] - res["stage3"]["depth_values"][0, 0]).abs().mean())
        np.savez(out, depth=d, step=step)
    return fig


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="640x512,1152x864", help="comma-separated WxH")
    ap.add_argument("--configs", default=None, help="comma-separated: official,fp32,bf16[,fp16] (default by device)")
    ap.add_argument("--device", default="auto", help="auto | cpu | cuda")
    ap.add_argument("--views", type=int, default=5)
    ap.add_argument("--repeat", type=int, default=1, help="forward passes per config (min time reported)")
    ap.add_argument("--one", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--out", default=None, help=argparse.SUPPRESS)
    a = ap.parse_args()
    device = ("cuda" if torch.cuda.is_available() else "cpu") if a.device == "auto" else a.device
    if a.one:
        config, size = a.one.split("@")
        print("RESULT " + json.dumps(one(config, size, device, a.views, a.repeat, a.out)), flush=True)
        return
    configs = a.configs.split(",") if a.configs else (["official", "fp32", "bf16"] + (["fp16"] if device == "cuda" else []))
    tmp = Path(os.environ.get("TMPDIR", "/tmp")) / f"bench_gomvs_{os.getpid()}"
    tmp.mkdir(parents=True, exist_ok=True)
    rows = []
    cpu = torch.backends.cpu.get_cpu_capability()
    print(f"# device {device}  torch {torch.__version__}  cpu capability {cpu}  threads {torch.get_num_threads()}  "
          f"views {a.views}  weights {'golden random' if GOLDEN.exists() else 'random init'}", flush=True)
    for size in a.sizes.split(","):
        for config in configs:
            out = tmp / f"{config}_{size}.npz"
            cmd = [sys.executable, __file__, "--one", f"{config}@{size}", "--device", device, "--views", str(a.views),
                   "--repeat", str(a.repeat), "--out", str(out)]
            p = subprocess.run(cmd, capture_output=True, text=True)
            line = [ln for ln in p.stdout.splitlines() if ln.startswith("RESULT ")]
            if p.returncode != 0 or not line:
                print(f"{size} {config}: failed: {p.stderr.strip().splitlines()[-1] if p.stderr.strip() else p.returncode}",
                      flush=True)
                continue
            fig = json.loads(line[0][7:])
            ref = tmp / f"official_{size}.npz"
            if ref.exists() and out.exists():
                r, o = np.load(ref), np.load(out)
                fig["same"] = float((np.abs(o["depth"] - r["depth"]) <= 1e-4 * np.abs(r["depth"])).mean())
                fig["within_step"] = float((np.abs(o["depth"] - r["depth"]) <= float(r["step"]) * 1.001).mean())
            rows.append(fig)
            _print_row(fig, rows)
    print()
    print(f"| size | config | s/view | peak RSS MB |{' peak GPU MB |' if device == 'cuda' else ''} speed-up vs official "
          "| memory vs official | depth same | within 1 step |")
    print("|---|---|---|---|" + ("---|" if device == "cuda" else "") + "---|---|---|---|")
    for f in rows:
        base = next((r for r in rows if r["size"] == f["size"] and r["config"] == "official"), None)
        mem_key = "peak_gpu_mb" if device == "cuda" else "peak_rss_mb"
        sp = f"{base['seconds'] / f['seconds']:.2f}x" if base else "-"
        mem = f"{f[mem_key] / base[mem_key]:.2f}" if base else "-"
        gpu = f" {f['peak_gpu_mb']:.0f} |" if device == "cuda" else ""
        print(f"| {f['size']} | {f['config']} | {f['seconds']:.2f} | {f['peak_rss_mb']:.0f} |{gpu} {sp} | {mem} | "
              f"{100 * f.get('same', float('nan')):.2f} % | {100 * f.get('within_step', float('nan')):.2f} % |")


def _print_row(f: dict, rows: list) -> None:
    extra = f"  gpu {f['peak_gpu_mb']:.0f} MB" if "peak_gpu_mb" in f else ""
    agree = f"  same {100 * f['same']:.2f} %  <=1step {100 * f['within_step']:.2f} %" if "same" in f else ""
    print(f"{f['size']:>9} {f['config']:>8}: {f['seconds']:7.2f} s (first {f['seconds_first']:.2f})  "
          f"peak RSS {f['peak_rss_mb']:.0f} MB{extra}{agree}", flush=True)


if __name__ == "__main__":
    main()
