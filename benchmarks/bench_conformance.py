"""CLI conformance with the official model: `gomvs import` + `gomvs depth --weights` on the golden scene.

Usage:
    python benchmarks/bench_conformance.py            # this checkout
    python benchmarks/bench_conformance.py --repo /work/main   # another checkout (e.g. the baseline)

Writes the golden vector (shared/reference/golden) as a user's MVSNet-layout scene (tests/golden_scene.py),
imports it, runs the depth stage in fp32 on CPU, and prints the share of stage-3 depth pixels equal (every
bit) to our network run in process on what the release's loader reads from the same scene
(tests/golden_scene.py restates it; with the float64 normal that is exactly the golden inputs), and
within 1e-4 of the release's outputs.npz.
The normal map is written twice: float32 (as released maps are) and float64 (exact (n + 1) / 2).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repo", type=Path, default=HERE, help="checkout whose pipelines/ and CLI are measured")
    ap.add_argument("--shared", type=Path, default=HERE.parent / "shared")
    args = ap.parse_args()
    sys.path[:0] = [str(args.repo), str(HERE / "tests")]
    import torch
    from click.testing import CliRunner
    from golden_scene import official_inputs, write_normal_npy, write_scene

    from gomvs_cli.main import cli
    from pipelines.depth.gomvs_net import load_gomvs, stage_projections
    from pipelines.io import read_pfm

    g = args.shared / "reference" / "golden"
    inp, out = np.load(g / "inputs.npz"), np.load(g / "outputs.npz")
    model = load_gomvs(g / "gomvs_random.ckpt")
    ref = out["stage3.depth"]

    def official(scene: Path, npy: Path) -> np.ndarray:
        """Our network in process on what the release's loader reads from the scene (3 views)."""
        o = official_inputs(scene, npy, [0, 1, 2])
        e, k = torch.from_numpy(o["extrinsics"])[None], torch.from_numpy(o["intrinsics"])[None]
        with torch.inference_mode():
            return model(torch.from_numpy(o["imgs"])[None], stage_projections(e, k),
                         torch.from_numpy(o["depth_values"])[None], torch.from_numpy(o["normal"])[None]
                         )["depth"][0].numpy()

    print(f"repo {args.repo}  load {open('/proc/loadavg').read().split()[:3]}")
    for dtype in ("float32", "float64"):
        with tempfile.TemporaryDirectory() as tmp:
            tmp = Path(tmp)
            scene = write_scene(tmp / "scene", inp)
            r = CliRunner().invoke(cli, ["import", str(scene), "-w", str(tmp / "ws")], catch_exceptions=False)
            assert r.exit_code == 0, r.output
            npy = tmp / "ws" / "normals" / "00000000.npy"
            if dtype == "float64":
                write_normal_npy(npy, inp["normal"])
            else:
                npy.parent.mkdir(parents=True, exist_ok=True)
                np.save(npy, ((inp["normal"] + 1.0) * 0.5).astype(np.float32))
            r = CliRunner().invoke(cli,
                                   ["depth", "-w", str(tmp / "ws"), "--weights", str(g / "gomvs_random.ckpt"),
                                         "--views", "0", "--num-views", "3", "--precision", "fp32",
                                    "--device",
                                         "cpu"], catch_exceptions=False)
            assert r.exit_code == 0, r.output
            d = read_pfm(tmp / "ws" / "depth" / "00000000.pfm")
            ours = official(scene, npy)
            if dtype == "float64":
                print("in-process vs outputs.npz: "
                      f"{100 * np.mean(np.abs(ours - ref) <= 1e-4 * np.abs(ref)):.4f} % "
                      "within 1e-4")
            exact = np.mean(d == ours)
            rel = np.mean(np.abs(d - ref) <= 1e-4 * np.abs(ref))
            print(f"import+depth, {dtype} normal npy: {100 * exact:.4f} % bit-equal to in-process "
                  f"({int((d != ours).sum())} px differ); {100 * rel:.4f} % within 1e-4 of outputs.npz")


if __name__ == "__main__":
    os.environ.setdefault("GOMP_SPINCOUNT", "10000")
    main()
