"""Where bf16 loses agreement with fp32, and what keeping a layer in float32 costs.

Usage:
    python benchmarks/bench_gomvs_bf16.py                        # 640x512, the default variants
    python benchmarks/bench_gomvs_bf16.py --size 640x512 --repeat 3 --variants "prob;conv11,prob;s3"

Each variant is a bf16 forward (bench_gomvs.py's ``bf16`` config) whose listed GCA U-Net layers keep
their float32 weights and GEMMs (``GoMVS.configure(float32_layers=...)``; the names are the U-Net's
children: conv0 ... conv11, prob, in all three stages; ``s1``..``s3``: every layer of that stage's
U-Net; ``default``: the shipped rule, model.BF16_FLOAT32_LAYERS). ``prob`` alone is close to the
previous rule (only the logits layer in float32, then with bf16-rounded weights). For each it prints:
- agreement as bench_gomvs.py counts it ("same" = depth within 1e-4 relative): on the golden
  vector's stage 3 against the official outputs (shared/reference/golden), per stage 1/2/3, and on
  the synthetic scene against our fp32 forward (which equals the official there at >= 99.99 %);
- CPU seconds of one forward on the scene (all threads), the median of ``--repeat`` fresh processes,
  interleaved with the other variants, so the cost of each float32 layer is a ratio
  measured under the same load.
"""

from __future__ import annotations

import os

os.environ.setdefault("GOMP_SPINCOUNT", "10000")  # before torch loads: see gomvs_cli/__init__.py

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_gomvs as bg  # noqa: E402  (the scene, the configs and the golden vector)

DEFAULT_VARIANTS = "fp32;prob;conv11,prob;default"


def build_variant(variant: str):
    """'fp32', 'default' (bf16 as shipped: model.BF16_FLOAT32_LAYERS), or a bf16 model whose listed
    U-Net layers stay float32 ('s1'..'s3': that stage's whole U-Net)."""
    from pipelines.depth.gomvs_net import load_gomvs

    model = load_gomvs(bg.GOLDEN)
    if variant == "fp32":
        return model.configure(impl="banded", channels_last=False, dtype=torch.float32)
    if variant == "default":
        return model.configure(impl="banded", channels_last=True, dtype=torch.bfloat16)
    names = tuple(n for n in variant.split(",") if n)
    stages = [int(n[1]) - 1 for n in names if len(n) == 2 and n[0] == "s" and n[1].isdigit()]
    layers = tuple(n for n in names if not (len(n) == 2 and n[0] == "s"))
    model.configure(impl="banded", channels_last=True, dtype=torch.bfloat16, float32_layers=layers)
    if stages:  # a whole stage's U-Net in float32: its float32 weights again
        fresh = load_gomvs(bg.GOLDEN)
        for s in stages:
            model.cost_regularization[s].to(torch.float32).load_state_dict(fresh.cost_regularization[s].state_dict())
    return model


def one(variant: str, size: str, out: str, golden: bool) -> dict:
    from pipelines.depth.gomvs_net import heap, stage_projections

    heap.bound_heap()
    w, h = (int(v) for v in size.split("x"))
    imgs, ext, K, dv, normal = bg.synthetic_scene(w, h, 5)
    model = build_variant(variant)
    args = (imgs, stage_projections(ext, K), dv, normal)
    fig = {"variant": variant}
    with torch.inference_mode():
        wi, we, wk, wdv, wn = bg.synthetic_scene(128, 96, 5)  # warm-up: libraries, pools, C kernels
        model(wi, stage_projections(we, wk), wdv, wn)
        t, c = time.perf_counter(), time.process_time()
        res = model(*args)
        fig["seconds"], fig["cpu_seconds"] = time.perf_counter() - t, time.process_time() - c
        np.save(out, res["depth"][0].float().numpy())
        if golden:
            g = bg.GOLDEN.parent
            inp, ref = np.load(g / "inputs.npz"), np.load(g / "outputs.npz")
            proj = {f"stage{s}": torch.from_numpy(inp[f"proj_stage{s}"])[None] for s in (1, 2, 3)}
            r = model(torch.from_numpy(inp["imgs"])[None], proj, torch.from_numpy(inp["depth_values"])[None],
                      torch.from_numpy(inp["normal"])[None])
            fig["golden"] = [bg.same_fraction(r[f"stage{s}"]["depth"][0].float().numpy(), ref[f"stage{s}.depth"]) for s in (1, 2, 3)]
    return fig


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", default="640x512", help="WxH of the synthetic scene")
    ap.add_argument("--variants", default=DEFAULT_VARIANTS,
                    help="';'-separated: 'fp32', or comma-separated float32 layers of a bf16 forward ('' = none)")
    ap.add_argument("--repeat", type=int, default=3, help="interleaved rounds, fresh process each (median CPU s)")
    ap.add_argument("--one", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--out", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--golden", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.one is not None:
        print("RESULT " + json.dumps(one(a.one, a.size, a.out, a.golden)), flush=True)
        return
    if not bg.GOLDEN.exists():
        sys.exit(f"the golden vector is missing: {bg.GOLDEN} (set GOMVS_SHARED to the shared folder)")
    variants = a.variants.split(";")
    if "fp32" not in variants:
        variants = ["fp32"] + variants  # the reference of the scene's agreement
    tmp = Path(os.environ.get("TMPDIR", "/tmp")) / f"bench_gomvs_bf16_{os.getpid()}"
    tmp.mkdir(parents=True, exist_ok=True)
    print(f"# size {a.size}  threads {torch.get_num_threads()}  loadavg {' '.join(f'{x:.2f}' for x in os.getloadavg())}",
          flush=True)
    runs: dict[str, list[dict]] = {v: [] for v in variants}
    for r in range(a.repeat):
        for i, v in enumerate(variants):
            cmd = [sys.executable, __file__, "--one", v, "--size", a.size, "--out", str(tmp / f"{i}.npy")]
            p = subprocess.run(cmd + (["--golden"] if r == 0 else []), capture_output=True, text=True)
            line = [ln for ln in p.stdout.splitlines() if ln.startswith("RESULT ")]
            if p.returncode != 0 or not line:
                sys.exit(f"variant {v!r} failed: {p.stderr.strip().splitlines()[-1:] or p.returncode}")
            fig = json.loads(line[0][7:])
            if r == 0:
                fig["scene_same"] = bg.same_fraction(np.load(tmp / f"{i}.npy"), np.load(tmp / f"{variants.index('fp32')}.npy"))
            runs[v].append(fig)
            print(f"round {r + 1} {v or '(all bf16)':>22}: cpu {fig['cpu_seconds']:.2f} s  wall {fig['seconds']:.2f} s  "
                  f"loadavg {os.getloadavg()[0]:.2f}", flush=True)
    cpu = {v: float(np.median([f["cpu_seconds"] for f in runs[v]])) for v in variants}
    base = cpu.get("prob")  # the previous bf16 rule: only the logits layer in float32
    print(f"\n# loadavg at the end {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    print("| float32 layers (else bf16) | golden stage 1 / 2 / 3 same | scene same vs fp32 | CPU s (median) | speed vs fp32 | CPU vs 'prob' |")
    print("|---|---|---|---|---|---|")
    for v in variants:
        f0 = runs[v][0]
        gold = " / ".join(f"{100 * x:.2f} %" for x in f0["golden"])
        rel = f"{cpu[v] / base:.2f}x" if base else "-"
        print(f"| {v or '(none: all bf16)'} | {gold} | {100 * f0['scene_same']:.2f} % | {cpu[v]:.2f} | "
              f"{cpu['fp32'] / cpu[v]:.2f}x faster | {rel} |")


if __name__ == "__main__":
    main()
