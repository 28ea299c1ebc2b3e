"""Time `gomvs eval --dtu` on a 2 M-point cloud; prints wall time and peak memory.

Writes its own synthetic DTU ground truth in the official formats (ObsMask/ObsMask1_10.mat,
ObsMask/Plane1.mat, Points/stl/stl001_total.ply: a 25 mm dome on a floor, stl at 0.2 mm) and a
reconstruction of N random surface points (dome with a missing cap, floor beyond the mask, 0.05 mm
noise, outliers), then runs the real command in a fresh process and reads its peak RSS.

    python benchmarks/bench_eval.py [--points 2000000] [--keep DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import scipy.io

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from pipelines import io  # noqa: E402

BB = np.array([[-80.0, -80.0, -10.0], [80.0, 80.0, 40.0]])


def _dome(rng, n, radius=25.0):
    z = rng.uniform(0, 1, n)  # uniform in z on a hemisphere = uniform in area
    phi = rng.uniform(0, 2 * np.pi, n)
    r = np.sqrt(1 - z**2)
    return radius * np.c_[r * np.cos(phi), r * np.sin(phi), z]


def _floor(rng, n, r0, r1):
    r = np.sqrt(rng.uniform(r0**2, r1**2, n))
    phi = rng.uniform(0, 2 * np.pi, n)
    return np.c_[r * np.cos(phi), r * np.sin(phi), np.full(n, 0.0371)]


def make_gt(root: Path, rng) -> int:
    dome_area, floor_area = 2 * np.pi * 25**2, np.pi * (75**2 - 25**2)
    stl = np.concatenate([_dome(rng, int(dome_area / 0.04)), _floor(rng, int(floor_area / 0.04), 25, 75)])
    res = 1.0
    shape = tuple(((BB[1] - BB[0]) / res).astype(int) + 1)
    c = BB[0] + np.stack(np.meshgrid(*[np.arange(s) for s in shape], indexing="ij"), -1) * res
    mask = ((np.abs(np.linalg.norm(c, axis=-1) - 25) <= 3) & (c[..., 2] >= -3)) | (
        (np.abs(c[..., 2]) <= 3) & (np.linalg.norm(c[..., :2], axis=-1) <= 60))
    (root / "ObsMask").mkdir(parents=True)
    (root / "Points" / "stl").mkdir(parents=True)
    scipy.io.savemat(root / "ObsMask" / "ObsMask1_10.mat", {"ObsMask": mask, "BB": BB, "Res": np.array([[res]])})
    scipy.io.savemat(root / "ObsMask" / "Plane1.mat", {"P": np.array([[0.01], [0], [1], [0.2]])})
    io.write_ply(root / "Points" / "stl" / "stl001_total.ply", stl)
    return len(stl)


def make_cloud(path: Path, rng, n: int) -> None:
    n_out = n // 100
    dome = _dome(rng, int(0.45 * n))
    dome = dome[dome[:, 0] < 15]
    floor = _floor(rng, n - len(dome) - n_out, 25, 70)
    surf = np.concatenate([dome, floor])
    surf += rng.normal(0, 0.05, surf.shape)
    outliers = np.concatenate([rng.uniform(BB[0], BB[1], (n_out // 2, 3)), rng.uniform(200, 300, (n_out - n_out // 2, 3))])
    io.write_ply(path, np.concatenate([surf, outliers]).astype(np.float32))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=2_000_000)
    ap.add_argument("--keep", type=Path, help="write the data here and keep it")
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp:
        root = args.keep or Path(tmp)
        root.mkdir(parents=True, exist_ok=True)
        n_stl = make_gt(root / "gt", rng) if not (root / "gt").exists() else None
        cloud = root / "cloud.ply"
        if not cloud.exists():
            make_cloud(cloud, rng, args.points)
        cmd = [sys.executable, "-c", "from gomvs_cli.main import cli; cli()", "-q", "eval", str(cloud),
               "--dtu", str(root / "gt"), "--scan", "1", "-o", str(root / "report")]
        load = os.getloadavg()[0]  # the machine is shared: wall time means little when this is high
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True)
        wall = time.perf_counter() - t0
        if proc.returncode:
            sys.exit(f"gomvs eval failed:\n{proc.stderr}")
        ru = resource.getrusage(resource.RUSAGE_CHILDREN)
        peak, cpu = ru.ru_maxrss / 1024, ru.ru_utime + ru.ru_stime  # KiB -> MiB (Linux)
        rep = json.loads((root / "report" / "report.json").read_text())["results"][0]
        s = rep["scores"]
        print("| points | stl points | after 0.2 mm | in mask | acc (mm) | comp (mm) | scoring (s) | total wall (s) | total CPU (s) | load avg | peak RSS (MiB) |")
        print("|---|---|---|---|---|---|---|---|---|---|---|")
        print(f"| {s['n_points']} | {n_stl or '-'} | {s['n_reduced']} | {s['n_in_mask']} | {s['accuracy']:.5f} | "
              f"{s['completeness']:.5f} | {rep['seconds']:.2f} | {wall:.2f} | {cpu:.2f} | {load:.1f} | {peak:.0f} |")
        print("scoring = dtu.evaluate (reduction, mask, both distance directions, colours); total = the whole `gomvs eval` "
              "process: imports, PLY reading, scoring, coloured clouds, plots; CPU = user + sys of that process")


if __name__ == "__main__":
    main()
