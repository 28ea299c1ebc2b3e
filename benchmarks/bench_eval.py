"""Time `gomvs eval --dtu` and `gomvs eval --eth3d` on 2 M-point clouds; prints wall and CPU time,
the scoring time inside the process, and peak memory.

DTU: its own synthetic ground truth in the official formats (ObsMask/ObsMask1_10.mat,
ObsMask/Plane1.mat, Points/stl/stl001_total.ply: a 25 mm dome on a floor, stl at 0.2 mm) and a
reconstruction of N random surface points (dome with a missing cap, floor beyond the mask, 0.05 mm
noise, outliers). ETH3D: a 8 x 6 m room seen by two laser scans (scanner frames + scan_alignment.mlp,
1.2 M GT points) and N reconstruction points (noisy surface samples, free-space and occluded clutter).
Each run is the real command in a fresh process. ``--code DIR`` (repeatable) runs the command with
another checkout's code on the same data, so a before/after comparison is one invocation.

The reference (on by default, ``--no-reference`` skips it): the official procedures restated, timed
in fresh processes on the same files in the same invocation: DTU by benchmarks/ref_dtueval.py
(DTUeval-python's eval.py: sklearn + the per-point Python loop; needs scikit-learn), ETH3D by
benchmarks/ref_eth3d.cc (ETH3DMultiViewEvaluation's loops and hash maps in C++, -O3, OpenMP as the
official; built here with g++ and Debian's libnanoflann-dev). The last table gives reference time /
gomvs time ("x faster"), for wall and CPU seconds, medians over --repeat runs.

    python benchmarks/bench_eval.py [--points 2000000] [--keep DIR] [--bench dtu eth3d] [--repeat 3]
                                    [--code /work/main --code .] [--no-reference]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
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
    scipy.io.savemat(root / "ObsMask" / "ObsMask1_10.mat",
                     {"ObsMask": mask, "BB": BB, "Res": np.array([[res]])})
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
    outliers = np.concatenate([rng.uniform(BB[0], BB[1], (n_out // 2, 3)),
                               rng.uniform(200, 300, (n_out - n_out // 2, 3))])
    io.write_ply(path, np.concatenate([surf, outliers]).astype(np.float32))


def make_eth3d(root: Path, rng, n: int) -> None:
    """Two scans of a room (floor z = 0, walls at x = +-4, y = +-3, a 1 m box) and a cloud of n points."""
    def surface(k):
        pts = []
        a = k // 6
        pts.append(np.c_[rng.uniform(-4, 4, 2 * a), rng.uniform(-3, 3, 2 * a), np.zeros(2 * a)])
        for x in (-4.0, 4.0):
            pts.append(np.c_[np.full(a, x), rng.uniform(-3, 3, a), rng.uniform(0, 2.5, a)])
        for y in (-3.0, 3.0):
            pts.append(np.c_[rng.uniform(-4, 4, a), np.full(a, y), rng.uniform(0, 2.5, a)])
        return np.concatenate(pts)

    gt = root / "gt" / "dslr_scan_eval"
    gt.mkdir(parents=True)
    mats = []
    for k, (t, yaw) in enumerate((((-1.5, 0.5, 1.6), 20.0), ((2.0, -1.0, 1.4), -70.0))):
        T = np.eye(4)
        c, s_ = np.cos(np.radians(yaw)), np.sin(np.radians(yaw))
        T[:3, :3] = [[c, -s_, 0], [s_, c, 0], [0, 0, 1]]
        T[:3, 3] = t
        g = surface(600_000)
        io.write_ply(gt / f"scan{k + 1}.ply", ((g - T[:3, 3]) @ T[:3, :3]).astype(np.float32))
        mats.append(T)
    rows = "".join(f'  <MLMesh label="scan{k + 1}.ply" filename="scan{k + 1}.ply">\n   <MLMatrix44>\n'
                   + "".join(" ".join(f"{v:.9g}" for v in r) + " \n" for r in T)
                   + "</MLMatrix44>\n  </MLMesh>\n"
                   for k, T in enumerate(mats))
    (gt / "scan_alignment.mlp").write_text("<!DOCTYPE MeshLabDocument>\n<MeshLabProject>\n "
                                           f"<MeshGroup>\n{rows}"
                                           " </MeshGroup>\n</MeshLabProject>\n")
    surf = surface(int(n * 0.85))
    surf += rng.normal(0, 0.005, surf.shape)
    free = rng.uniform([-3.5, -2.5, 0.3], [3.5, 2.5, 2.2], (n - len(surf) - n // 20, 3))
    behind = np.c_[rng.uniform(4.1, 4.6, n // 20), rng.uniform(-3, 3, n // 20), rng.uniform(0, 2.5, n // 20)]
    io.write_ply(root / "eth3d_cloud.ply", np.concatenate([surf, free, behind]).astype(np.float32))


def timed(cmd: list[str], env: dict | None = None,
          cwd: Path | None = None) -> tuple[dict, subprocess.CompletedProcess]:
    """Run ``cmd`` in a fresh process: wall, CPU (user + sys), peak RSS (MiB), and the process.

    The figures are that child's own (os.wait4): RUSAGE_CHILDREN's maxrss is the largest child so far."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=cwd)
    with ThreadPoolExecutor(2) as ex:  # drain both pipes while waiting
        out, err = ex.submit(proc.stdout.read), ex.submit(proc.stderr.read)
        _, status, ru = os.wait4(proc.pid, 0)
        done = subprocess.CompletedProcess(cmd, os.waitstatus_to_exitcode(status), out.result(), err.result())
    wall = time.perf_counter() - t0
    proc.returncode = done.returncode  # reaped here: Popen must not wait again
    if done.returncode:
        sys.exit(f"{' '.join(cmd[:3])} ... failed:\n{done.stderr}")
    return {"wall": wall, "cpu": ru.ru_utime + ru.ru_stime, "peak": ru.ru_maxrss / 1024}, done


def run_cli(code: Path, args: list[str]) -> dict:
    """One `gomvs ...` in a fresh process with ``code`` first on the path: wall, CPU, peak RSS."""
    env = {**os.environ, "PYTHONPATH": str(code)}
    cmd = [sys.executable, "-c", "from gomvs_cli.main import cli; cli()", "-q", *args]
    return timed(cmd, env, cwd=code)[0]  # cwd: its own gomvs_cli


HERE = Path(__file__).resolve().parent


def build_eth3d_reference(root: Path) -> Path | None:
    """Compile ref_eth3d.cc (not timed); None with the reason printed when it cannot be built."""
    exe = root / "ref_eth3d"
    cxx = shutil.which("g++") or shutil.which("c++")
    if cxx is None:
        print("ETH3D reference skipped: no C++ compiler")
        return None
    proc = subprocess.run([cxx, "-O3", "-DNDEBUG", "-fopenmp", "-o", str(exe), str(HERE / "ref_eth3d.cc")],
                          capture_output=True, text=True)
    if proc.returncode:
        print("ETH3D reference skipped: it did not build (needs nanoflann.hpp: apt-get install "
              "libnanoflann-dev):\n"
              + proc.stderr.strip().splitlines()[0])
        return None
    return exe


def run_reference(bench: str, root: Path, k: int, exe: Path | None) -> dict | None:
    """One run of the restated official procedure on the benchmark's files (see the module doc)."""
    if bench == "dtu":
        try:
            import sklearn  # noqa: F401
        except ImportError:
            print("DTU reference skipped: scikit-learn is missing (pip install scikit-learn==1.9.1)")
            return None
        vis = root / f"ref_dtu_{k}"
        vis.mkdir(exist_ok=True)
        r, proc = timed([sys.executable, str(HERE / "ref_dtueval.py"), "--data", str(root / "cloud.ply"),
                         "--scan", "1",
                         "--dataset_dir", str(root / "gt"), "--vis_out_dir", str(vis), "--seed", "0"])
        acc, comp, _ = map(float, proc.stdout.split()[-3:])
        r["scores"] = f"acc {acc:.5f} comp {comp:.5f} mm"
    else:
        if exe is None:
            return None
        r, proc = timed([str(exe), str(root / "eth3d" / "eth3d_cloud.ply"),
                         str(root / "eth3d" / "gt" / "dslr_scan_eval" / "scan_alignment.mlp"),
                         "0.01,0.02,0.05,0.1,0.2,0.5"])
        lines = {ln.split(":")[0]: ln.split(":")[1].split() for ln in proc.stdout.splitlines() if ":" in ln}
        r["scores"] = (f"acc/comp/F1 @2cm {float(lines['Accuracies'][1]):.4f} "
                       f"{float(lines['Completenesses'][1]):.4f} {float(lines['F1-scores'][1]):.4f}")
    r["steps"] = proc.stderr.strip().splitlines()[-1] if proc.stderr.strip() else ""
    return r


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=2_000_000)
    ap.add_argument("--keep", type=Path, help="write the data here and keep it")
    ap.add_argument("--bench", nargs="+", default=["dtu", "eth3d"], choices=["dtu", "eth3d"])
    ap.add_argument("--code", type=Path, action="append",
                    help="checkout whose code runs (repeatable; default: this one)")
    ap.add_argument("--repeat", type=int, default=1, help="runs per checkout; the table gives medians")
    ap.add_argument("--no-reference", action="store_true", help="skip the restated official programs")
    ap.add_argument("--reference-repeat", type=int, help="runs of each reference (default: --repeat)")
    args = ap.parse_args()
    codes = [c.resolve() for c in (args.code or [Path(__file__).resolve().parents[1]])]
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp:
        root = args.keep or Path(tmp)
        root.mkdir(parents=True, exist_ok=True)
        if "dtu" in args.bench and not (root / "gt").exists():
            make_gt(root / "gt", rng)
        if "dtu" in args.bench and not (root / "cloud.ply").exists():
            make_cloud(root / "cloud.ply", rng, args.points)
        if "eth3d" in args.bench and not (root / "eth3d" / "eth3d_cloud.ply").exists():
            make_eth3d(root / "eth3d", rng, args.points)
        print("| benchmark | code | points | scores | scoring (s) | total wall (s) | total CPU (s) | load "
              "avg | peak RSS (MiB) |")
        print("|---|---|---|---|---|---|---|---|---|")
        for code in codes:  # a checkout with C kernels builds them on first use: not part of the timing
            subprocess.run([sys.executable, "-c",
                            "try:\n from pipelines.evaluate import native; native.lib(); getattr(native, "
                            "\"scan_lib\", list)()\nexcept ImportError: pass"],
                           env={**os.environ, "PYTHONPATH": str(code)}, cwd=code)
        exe = build_eth3d_reference(root) if "eth3d" in args.bench and not args.no_reference else None
        meds: dict = {}
        for bench in args.bench:
            if not args.no_reference:
                refs = []
                for k in range(args.reference_repeat or args.repeat):
                    load = os.getloadavg()[0]
                    r = run_reference(bench, root, k, exe)
                    if r is None:
                        break
                    refs.append({**r, "load": load})
                if refs:
                    med = {k: float(np.median([x[k] for x in refs])) for k in ("wall", "cpu", "load", "peak")}
                    meds[(bench, "reference")] = med
                    name = "DTUeval-python (restated)" if bench == "dtu" else "ETH3D C++ (restated)"
                    print(f"| {bench} | {name} | {args.points} | {refs[0]['scores']} | - | "
                          f"{med['wall']:.2f} | {med['cpu']:.2f} | {med['load']:.1f} | {med['peak']:.0f} |",
                          flush=True)
                    print(f"|  | reference steps: {refs[0]['steps']} |  |  |  |  |  |  |  |", flush=True)
            for code in codes:
                runs = []
                for k in range(args.repeat):
                    out = root / f"report_{bench}_{k}"
                    if bench == "dtu":
                        cli = ["eval", str(root / "cloud.ply"), "--dtu", str(root / "gt"), "--scan", "1",
                               "-o", str(out)]
                    else:
                        cli = ["eval", str(root / "eth3d" / "eth3d_cloud.ply"), "--eth3d",
                               str(root / "eth3d" / "gt"), "-o", str(out)]
                    # the machine is shared: wall time means little when this is high
                    load = os.getloadavg()[0]
                    r = run_cli(code, cli)
                    rep = json.loads((out / "report.json").read_text())["results"][0]
                    s = rep["scores"]
                    if bench == "dtu":
                        r["scores"] = f"acc {s['accuracy']:.5f} comp {s['completeness']:.5f} mm"
                    else:
                        r["scores"] = (f"acc/comp/F1 @2cm {s['accuracy'][1]:.4f} {s['completeness'][1]:.4f} "
                                       f"{s['f1'][1]:.4f}")
                    runs.append({**r, "load": load, "seconds": rep["seconds"], "n": s["n_points"]})
                med = {k: float(np.median([x[k] for x in runs]))
                       for k in ("seconds", "wall", "cpu", "load", "peak")}
                meds[(bench, str(code))] = med
                print(f"| {bench} | {code} | {runs[0]['n']} | {runs[0]['scores']} | {med['seconds']:.2f} | "
                      f"{med['wall']:.2f} | {med['cpu']:.2f} | {med['load']:.1f} | {med['peak']:.0f} |",
                      flush=True)
        if any(key[1] == "reference" for key in meds):
            print("\n| benchmark | code | reference / gomvs, wall | reference / gomvs, CPU "
                  "|\n|---|---|---|---|")
            for (bench, code), med in meds.items():
                ref = meds.get((bench, "reference"))
                if ref and code != "reference":
                    print(f"| {bench} | {code} | {ref['wall'] / med['wall']:.2f}x | "
                          f"{ref['cpu'] / med['cpu']:.2f}x |")
        print("scoring = the benchmark's evaluate() inside the process (reading GT, reduction / beam tests, "
              "distances, colours); total = the whole `gomvs eval` process: imports, PLY reading, scoring, "
              "coloured clouds, plots; CPU = user + sys of that process; medians over --repeat runs")


if __name__ == "__main__":
    main()
