"""GoMVS forward pass: seconds per view and peak memory, ours vs an official-style reference path.

Usage:
    python benchmarks/bench_gomvs.py                       # 640x512 and 1152x864, 5 views
    python benchmarks/bench_gomvs.py --sizes 640x512 --configs official,fp32,bf16 --repeat 3
    python benchmarks/bench_gomvs.py --busy 1              # the same with a busy process beside it

Configs (each forward runs in a fresh subprocess, so peak memory is that config's own; the
configs of one size are interleaved round by round and the median time is reported):
- ``official``: the release's formulation: one materialised 5-D grid_sample per GoConv3D
  (the 9x tensor for the whole volume), un-chunked warping, fp32, contiguous layout, torch ops.
- ``fp32``: our default fp32 path (C gather/epilogue + GEMM in cache-sized bands, fused warping).
- ``bf16``: what ``--precision bf16`` runs: on a CPU with bf16 hardware (AMX / AVX512-BF16) bf16 FPN,
  view weights and U-Net GEMMs, float32 volumes, geometry and logits; elsewhere float32, i.e. the
  fp32 config (backend.effective_precision; ``GOMVS_CPU_BF16=1`` forces bf16, the header says which).
- ``fp16``: CUDA only.
Each config also prints its per-part profile (pipelines/depth/gomvs_net/profile.py: wall and CPU
seconds and achieved GFLOP/s or GB/s of the feature net, warping, GCP gathers, GCA GEMMs (the
3-D aggregation convs), the rest of the regularisation, upsampling; then the forward's system CPU
seconds and minor page faults, i.e. fresh pages of freed volumes; then the cores its threads ran
on and the cores' worth of time they were runnable but waiting for a CPU, and with --busy the
cores the busy processes got meanwhile: under load, threads blocked on each other show as on-CPU
plus waiting well under the thread count), a per-layer profile of the
U-Nets' GoConv3D layers (the costliest LAYER_ROWS: CPU time split gather / GEMM / epilogue, GEMM
GFLOP/s), and its stage-3 agreement on the golden vector (shared/reference/golden).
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
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
LAYER_ROWS = 12  # the per-layer profile prints the costliest layers of each config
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
    from pipelines.depth.gomvs_net.backend import effective_precision

    model = load_gomvs(GOLDEN) if GOLDEN.exists() else GoMVS().eval()
    # What --precision gives on this device: bf16 runs float32 on a CPU without bf16 hardware.
    run_as = config if config == "official" else effective_precision(config, device)
    dtype = {"official": torch.float32, "fp32": torch.float32, "bf16": torch.bfloat16, "fp16": torch.float16}[run_as]
    if config == "official":
        model.configure(impl="reference", max_elems=None, channels_last=False, dtype=dtype)
    else:
        model.configure(impl="banded", channels_last=dtype != torch.float32, dtype=dtype)  # bf16: U-Nets too
    return model.to(device)


def golden_agreement(model, device: torch.device) -> float | None:
    """Fraction of stage-3 pixels with the golden vector's depth (within 1e-4 relative)."""
    g = GOLDEN.parent
    if not (g / "inputs.npz").exists():
        return None
    inp, out = np.load(g / "inputs.npz"), np.load(g / "outputs.npz")
    proj = {f"stage{s}": torch.from_numpy(inp[f"proj_stage{s}"])[None].to(device) for s in (1, 2, 3)}
    with torch.inference_mode():
        res = model(torch.from_numpy(inp["imgs"])[None].to(device), proj,
                    torch.from_numpy(inp["depth_values"])[None].to(device), torch.from_numpy(inp["normal"])[None].to(device))
    d, want = res["stage3"]["depth"][0].float().cpu().numpy(), out["stage3.depth"]
    return same_fraction(d, want)


def same_fraction(depth: np.ndarray, ref: np.ndarray) -> float:
    """The benchmark's agreement: the share of pixels whose depth is within 1e-4 relative of ref."""
    return float((np.abs(depth - ref) <= 1e-4 * np.abs(ref)).mean())


class ThreadClock:
    """(seconds on a CPU, seconds runnable but waiting for one), summed over this process's threads
    (Linux /proc/self/task/*/schedstat; zeros elsewhere). A thread's counters vanish when it ends (the
    C kernels' OpenMP teams come and go), so while started a sampler keeps each thread's last reading
    every 10 ms, and an ended thread counts with it (at most its last 10 ms are lost)."""

    def __init__(self) -> None:
        self.last: dict[str, tuple[int, int]] = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def _scan(self) -> None:
        for f in Path("/proc/self/task").glob("*/schedstat"):
            try:
                a, b = f.read_text().split()[:2]
            except (OSError, ValueError):  # a thread that ended meanwhile
                continue
            self.last[f.parent.name] = (int(a), int(b))

    def _run(self) -> None:
        while not self._stop.wait(0.01):
            self._scan()

    def __enter__(self) -> "ThreadClock":
        self._thread = threading.Thread(target=self._run, daemon=True, name="bench-clock")
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()

    def totals(self) -> tuple[float, float]:
        self._scan()
        return (sum(a for a, _ in self.last.values()) / 1e9, sum(b for _, b in self.last.values()) / 1e9)


def busy_seconds() -> float:
    """CPU seconds so far of the busy processes the parent runs (GOMVS_BENCH_BUSY: their pids)."""
    tot = 0.0
    for pid in filter(None, os.environ.get("GOMVS_BENCH_BUSY", "").split(",")):
        try:
            f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
            tot += (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")
        except (OSError, IndexError, ValueError):
            pass
    return tot


def one(config: str, size: str, device: str, views: int, repeat: int, out: str | None, golden: bool) -> dict:
    """Run one config in this process and return its figures (peak RSS / GPU memory included)."""
    from pipelines.depth.gomvs_net import heap, profile, stage_projections

    # The forward sets this heap policy itself at its first call; set before the scene is built, so
    # the scene's own freed arrays do not stay resident in the peak of any config (official included).
    heap.bound_heap()

    dev = torch.device(device)
    w, h = (int(v) for v in size.split("x"))
    imgs, ext, K, dv, normal = synthetic_scene(w, h, views)
    model = build(config, dev)
    args = (imgs.to(dev), {k: p.to(dev) for k, p in stage_projections(ext, K).items()}, dv.to(dev), normal.to(dev))
    with torch.inference_mode():  # warm-up on a small input: libraries, thread pools, the C kernels
        wi, we, wk, wdv, wn = synthetic_scene(128, 96, views)
        model(wi.to(dev), {k: p.to(dev) for k, p in stage_projections(we, wk).items()}, wdv.to(dev), wn.to(dev))
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    if dev.type == "cuda":
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
    times = []
    with torch.inference_mode():
        for _ in range(repeat):
            profile.start()  # the last pass's profile is kept (it costs a clock read per band)
            ru = resource.getrusage(resource.RUSAGE_SELF)
            with ThreadClock() as clock:
                (on0, wait0), b0 = clock.totals(), busy_seconds()
                t, c = time.perf_counter(), time.process_time()
                res = model(*args)
                if dev.type == "cuda":
                    torch.cuda.synchronize()
                times.append((time.perf_counter() - t, time.process_time() - c))
                (on1, wait1), b1 = clock.totals(), busy_seconds()
            ru1 = resource.getrusage(resource.RUSAGE_SELF)  # page faults: the kernel's share of the CPU time
            kernel = (ru1.ru_stime - ru.ru_stime, ru1.ru_minflt - ru.ru_minflt)
            # Where the threads' time went (under load: waiting for a CPU, or blocked on each other),
            # as cores over the forward's wall time; and the busy processes' cores meanwhile.
            wall = max(times[-1][0], 1e-9)
            sched = {"on_cpu_cores": (on1 - on0) / wall, "waiting_cores": (wait1 - wait0) / wall,
                     "busy_cores": (b1 - b0) / wall}
            parts = profile.stop()
            layers = profile.layers()
    fig = {"config": config, "size": size, "device": device, "threads": torch.get_num_threads(),
           "seconds": min(t for t, _ in times), "cpu_seconds": min(c for _, c in times),
           "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, "rss_before_mb": rss0,
           "profile": parts, "layers": layers, "loadavg": os.getloadavg()[0],
           "system_seconds": kernel[0], "minor_faults": kernel[1], "sched": sched}
    if golden:
        fig["golden_same"] = golden_agreement(model, dev)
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
    ap.add_argument("--repeat", type=int, default=3, help="interleaved rounds (fresh process each; median reported)")
    ap.add_argument("--official-repeat", type=int, default=1,
                    help="rounds of the (slow, memory-hungry) official config (default 1)")
    ap.add_argument("--busy", type=int, default=0, help="busy processes to run beside the benchmark (load test)")
    ap.add_argument("--one", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--out", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--golden", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args()
    from pipelines.depth.gomvs_net import gcp_fast  # GOMVS_BAND_WORKERS, for the header line
    from pipelines.depth.gomvs_net.backend import effective_precision

    device = ("cuda" if torch.cuda.is_available() else "cpu") if a.device == "auto" else a.device
    if a.one:
        config, size = a.one.split("@")
        print("RESULT " + json.dumps(one(config, size, device, a.views, 1, a.out, a.golden)), flush=True)
        return
    configs = a.configs.split(",") if a.configs else (["official", "fp32", "bf16"] + (["fp16"] if device == "cuda" else []))
    # The configs' depth maps, for the agreement columns; removed at the end (also on an error).
    tmp = Path(tempfile.mkdtemp(prefix="bench_gomvs_"))
    rows = []
    cpu = torch.backends.cpu.get_cpu_capability()
    # Each busy process spins until the benchmark ends, and stops by itself once its parent is gone
    # (a benchmark killed by a signal would otherwise leave it spinning).
    spin = f"import os\nwhile os.getppid() == {os.getpid()}:\n    for _ in range(100000): pass"
    busy = [subprocess.Popen([sys.executable, "-c", spin]) for _ in range(a.busy)]
    os.environ["GOMVS_BENCH_BUSY"] = ",".join(str(p.pid) for p in busy)  # the configs' runs read their CPU time
    t_busy = time.perf_counter()
    print(f"# device {device}  torch {torch.__version__}  cpu capability {cpu}  threads {torch.get_num_threads()}  "
          f"band workers {gcp_fast.band_workers()}  "
          f"bf16 runs {effective_precision('bf16', torch.device(device))} (GOMVS_CPU_BF16=1: bf16)  "
          f"views {a.views}  weights {'golden random' if GOLDEN.exists() else 'random init'}  busy processes {a.busy}  "
          f"loadavg {' '.join(f'{x:.2f}' for x in os.getloadavg())}", flush=True)
    try:
        for size in a.sizes.split(","):
            runs: dict[str, list[dict]] = {c: [] for c in configs}
            for r in range(a.repeat):
                for config in configs:
                    if config == "official" and r >= a.official_repeat:
                        continue
                    fig = _run_one(config, size, device, a, tmp, golden=r == 0)
                    if fig is not None:
                        runs[config].append(fig)
                        _print_row(fig)
            for config in configs:
                if runs[config]:
                    rows.append(_median(runs[config], tmp / f"official_{size}.npz", tmp / f"{config}_{size}.npz"))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
        busy_cpu = 0.0
        for p in busy:  # their own CPU seconds show the load was real (the scheduler gave them a core)
            p.kill()
            busy_cpu += sum(os.wait4(p.pid, 0)[2][:2])
    if busy:
        wall = time.perf_counter() - t_busy
        print(f"\n# busy processes: {len(busy)}, {busy_cpu:.0f} CPU s over {wall:.0f} s wall "
              f"(on average {busy_cpu / wall:.2f} cores of {os.cpu_count()})")
    print(f"\n# loadavg at the end {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    print(f"| size | config | wall s (median) | CPU s (median) | peak RSS MB |{' peak GPU MB |' if device == 'cuda' else ''} "
          "speed-up vs official (wall / CPU) | memory vs official | depth same | within 1 step | golden stage-3 same |")
    print("|---|---|---|---|---|" + ("---|" if device == "cuda" else "") + "---|---|---|---|---|")
    for f in rows:
        base = next((r for r in rows if r["size"] == f["size"] and r["config"] == "official"), None)
        mem_key = "peak_gpu_mb" if device == "cuda" else "peak_rss_mb"
        sp = f"{base['seconds'] / f['seconds']:.2f}x / {base['cpu_seconds'] / f['cpu_seconds']:.2f}x" if base else "-"
        mem = f"{f[mem_key] / base[mem_key]:.2f}" if base else "-"
        gpu = f" {f['peak_gpu_mb']:.0f} |" if device == "cuda" else ""
        gold = f"{100 * f['golden_same']:.3f} %" if f.get("golden_same") is not None else "-"
        print(f"| {f['size']} | {f['config']} | {f['seconds']:.2f} | {f['cpu_seconds']:.2f} | {f['peak_rss_mb']:.0f} |{gpu} "
              f"{sp} | {mem} | {100 * f.get('same', float('nan')):.3f} % | {100 * f.get('within_step', float('nan')):.3f} % "
              f"| {gold} |")
    print("\n## per-part profile (one forward: wall s / CPU s of all threads, share of the CPU time, "
          "rate per wall second and per CPU second)")
    for f in rows:
        tot = sum(v.get("cpu_seconds", 0.0) for v in f["profile"].values()) or 1.0
        cells = []
        for part, v in f["profile"].items():
            sec, cpu = max(v["seconds"], 1e-9), v.get("cpu_seconds", 0.0)
            unit, work = ("GFLOP/s", v["flops"] / 1e9) if v["flops"] else ("GB/s", v["bytes"] / 1e9)
            rate = f", {work / sec:.1f} / {work / max(cpu, 1e-9):.1f} {unit}" if work else ""
            cells.append(f"{part} {v['seconds']:.2f} / {cpu:.2f} s ({100 * cpu / tot:.0f} %{rate})")
        if "minor_faults" in f:  # included in the parts' CPU time above
            cells.append(f"of all that, in the kernel {f['system_seconds']:.2f} CPU s, "
                         f"{f['minor_faults'] / 1e3:.0f}k minor page faults")
        if f.get("sched"):  # threads: running / runnable but waiting; the busy processes meanwhile
            sc = f["sched"]
            cells.append(f"threads on a CPU {sc['on_cpu_cores']:.2f} cores, waiting for one {sc['waiting_cores']:.2f}"
                         + (f", busy processes {sc['busy_cores']:.2f}" if a.busy else ""))
        print(f"- {f['size']} {f['config']}: " + "; ".join(cells))
    print("\n## per-layer profile (the U-Nets' GoConv3D layers of one forward, by CPU time: wall s / CPU s of "
          "all threads, the CPU split gather / GEMM / epilogue, GEMM GFLOP/s per CPU second; a layer name with "
          "its input's D and size, i.e. its stage; the C path only)")
    for f in rows:
        layers = f.get("layers") or {}
        if not layers:
            continue
        top = sorted(layers.items(), key=lambda kv: -kv[1]["cpu_seconds"])
        tot = sum(v["cpu_seconds"] for _, v in top) or 1.0
        print(f"- {f['size']} {f['config']}: {len(top)} layers, {tot:.2f} CPU s in all")
        for name, v in top[:LAYER_ROWS]:
            rate = f", {v['flops'] / 1e9 / max(v['gemm_cpu'], 1e-9):.0f} GFLOP/s" if v["flops"] else " (direct)"
            print(f"  - {name}: {v['seconds']:.3f} / {v['cpu_seconds']:.3f} s ({100 * v['cpu_seconds'] / tot:.0f} %): "
                  f"{v['gather_cpu']:.3f} / {v['gemm_cpu']:.3f} / {v['epilogue_cpu']:.3f}{rate}")
        rest = top[LAYER_ROWS:]
        if rest:
            print(f"  - {len(rest)} more: {sum(v['cpu_seconds'] for _, v in rest):.3f} CPU s")


def _run_one(config: str, size: str, device: str, a, tmp: Path, golden: bool) -> dict | None:
    """One forward of one config in a fresh subprocess (its own peak memory); its depth saved to tmp."""
    out = tmp / f"{config}_{size}.npz"
    cmd = [sys.executable, __file__, "--one", f"{config}@{size}", "--device", device, "--views", str(a.views),
           "--out", str(out)] + (["--golden"] if golden else [])
    p = subprocess.run(cmd, capture_output=True, text=True)
    line = [ln for ln in p.stdout.splitlines() if ln.startswith("RESULT ")]
    if p.returncode != 0 or not line:
        print(f"{size} {config}: failed: {p.stderr.strip().splitlines()[-1] if p.stderr.strip() else p.returncode}",
              flush=True)
        return None
    return json.loads(line[0][7:])


def _median(runs: list[dict], ref: Path, out: Path) -> dict:
    """The run with the median wall time (its profile), the median CPU seconds of all runs (under load
    the steadier figure), the highest peak memory, agreement with the official's depth."""
    runs = sorted(runs, key=lambda f: f["seconds"])
    fig = dict(runs[len(runs) // 2])
    fig["cpu_seconds"] = float(np.median([f["cpu_seconds"] for f in runs]))
    fig["golden_same"] = next((f["golden_same"] for f in runs if f.get("golden_same") is not None), None)
    fig["peak_rss_mb"] = max(f["peak_rss_mb"] for f in runs)
    if ref.exists() and out.exists():
        r, o = np.load(ref), np.load(out)
        fig["same"] = same_fraction(o["depth"], r["depth"])
        fig["within_step"] = float((np.abs(o["depth"] - r["depth"]) <= float(r["step"]) * 1.001).mean())
    return fig


def _print_row(f: dict) -> None:
    extra = f"  gpu {f['peak_gpu_mb']:.0f} MB" if "peak_gpu_mb" in f else ""
    gold = f"  golden stage-3 same {100 * f['golden_same']:.3f} %" if f.get("golden_same") is not None else ""
    sc = f.get("sched") or {}
    cores = (f"  cores {sc['on_cpu_cores']:.2f} (waiting {sc['waiting_cores']:.2f}, busy {sc['busy_cores']:.2f})"
             if sc else "")
    print(f"{f['size']:>9} {f['config']:>8}: {f['seconds']:7.2f} s (cpu {f['cpu_seconds']:.2f})  "
          f"peak RSS {f['peak_rss_mb']:.0f} MB{extra}{gold}  loadavg {f['loadavg']:.2f}{cores}", flush=True)


if __name__ == "__main__":
    main()
