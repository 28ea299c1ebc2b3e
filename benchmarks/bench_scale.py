"""Depth-stage throughput: in-process vs local worker processes vs a two-node local Ray cluster.

    python benchmarks/bench_scale.py                        # 16 views 640x480, 2 repeats
    python benchmarks/bench_scale.py --views 24 --repeats 3 --no-ray

One synthetic scene (training-free method). Each repeat runs, in turn: ``--workers 1`` (in this
process), ``--workers N`` (local processes) and ``--ray`` on a local cluster of two nodes with one
CPU each (``ray.cluster_utils.Cluster``, started once, outside the timings), every run from an
empty depth stage. Ray's workers run at niceness 0 here (``RAY_worker_niceness``, Ray's default is
15), like the local ones. Prints the median wall time of each, views/s, the ratios the issue asks for,
CPU seconds per view (the work itself, both passes, which a busy machine does not inflate the
way it does wall time) and the driver's own CPU per view beside it, peak RSS per worker (from the manifest;
for workers 1 it is this process), whether every run's files equal the serial run's bit for bit, and the load
average before and after (the machine is shared: compare within one run).
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("GOMP_SPINCOUNT", "10000")  # as the CLI sets it

from pipelines import log  # noqa: E402
from pipelines.cameras import import_scene  # noqa: E402
from pipelines.depth import stage as depth_stage  # noqa: E402
from pipelines.normals import stage as normals_stage  # noqa: E402
from pipelines.parallel import ParallelConf  # noqa: E402
from pipelines.synth import render_scene  # noqa: E402
from pipelines.workspace import Workspace  # noqa: E402


def files(ws: Path) -> dict[str, bytes]:
    return {str(p.relative_to(ws)): p.read_bytes()
            for d in ("depth", "confidence") for p in (ws / d).glob("*.pfm")}


def timed(base: Path, work: Path, par: ParallelConf) -> tuple[float, float, list[dict], float, dict]:
    """One depth run from an empty stage: wall s, this (driver) process's CPU s, the workers of
    every pass (from the manifest), the busiest worker's CPU s summed over the passes (each pass
    ends at a barrier) and the files."""
    shutil.rmtree(work, ignore_errors=True)
    shutil.copytree(base, work)
    ws = Workspace(work)
    t0, c0 = time.perf_counter(), time.process_time()
    depth_stage.run(ws, depth_stage.DepthConf(parallel=par))
    wall, driver = time.perf_counter() - t0, time.process_time() - c0
    m = ws.manifest("depth")
    # one entry per pass (pass1, pass2, last)
    passes = [m[k] for k in m if k.startswith("workers") and m.get(k)]
    busiest = sum(max(w["cpu_seconds"] for w in p.values()) for p in passes)
    return wall, driver, [w for p in passes for w in p.values()], busiest, files(work)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--views", type=int, default=16)
    ap.add_argument("--size", type=int, nargs=2, default=[640, 480])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--no-ray", action="store_true")
    args = ap.parse_args()
    log.setup(quiet=True)
    load0 = os.getloadavg()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        scene = render_scene(tmp / "scene", kind="object", views=args.views, size=tuple(args.size), seed=2,
                             points=2000)
        base = Workspace(tmp / "base")
        import_scene.run(base, import_scene.ImportConf(scene=scene))
        normals_stage.run(base, normals_stage.NormalsConf())
        import cv2  # noqa: F401 - loaded before any timing, so that no run pays for the driver's imports
        import torch  # noqa: F401

        from pipelines.depth.classic import mvs  # noqa: F401
        cluster = None
        if not args.no_ray:
            from ray.cluster_utils import Cluster

            # Ray starts its workers at nice 15 (to keep its daemons responsive); the local workers run
            # at 0, and on this shared machine nice 15 alone halves a worker's CPU share.
            os.environ.setdefault("RAY_worker_niceness", "0")
            cluster = Cluster(initialize_head=True,
                              head_node_args={"num_cpus": 1, "include_dashboard": False})
            cluster.add_node(num_cpus=1)
            cluster.wait_for_nodes()
        runs = {"workers 1": ParallelConf(workers=1),
                f"workers {args.workers}": ParallelConf(workers=args.workers)}
        if cluster is not None:
            runs["ray 2 nodes x 1 cpu"] = ParallelConf(ray=cluster.address)
        times: dict[str, list[float]] = {k: [] for k in runs}
        mem: dict[str, list[float]] = {k: [] for k in runs}
        cpu: dict[str, list[float]] = {k: [] for k in runs}
        driver: dict[str, list[float]] = {k: [] for k in runs}
        bound: dict[str, list[float]] = {k: [] for k in runs}
        ref, same = None, {k: True for k in runs}
        try:
            for rep in range(args.repeats):
                for name, par in runs.items():
                    t, own, workers, busiest, out = timed(base.root, tmp / "ws", par)
                    times[name].append(t)
                    mem[name] += [w["peak_rss_mb"] for w in workers]
                    work = sum(w["cpu_seconds"] for w in workers)
                    cpu[name].append(work / args.views)
                    # The driver's CPU beside the views' (for workers 1 the views run in the driver)
                    driver[name].append((own - (work if name == "workers 1" else 0.0)) / args.views)
                    # Wall time if every process had a core to itself: the driver's CPU plus the
                    # busiest worker's per pass (a loaded machine's wall time says little)
                    bound[name].append(own + (busiest if name != "workers 1" else 0.0))
                    ref = ref if ref is not None else out
                    same[name] &= out == ref
                    print(f"repeat {rep + 1}: {name}: {t:.1f} s ({args.views / t:.3f} views/s), "
                          f"load {os.getloadavg()[0]:.1f}", flush=True)
        finally:
            if cluster is not None:
                cluster.shutdown()
    med = {k: statistics.median(v) for k, v in times.items()}
    print(f"\n{args.views} views {args.size[0]}x{args.size[1]}, training-free method, {args.repeats} "
          f"repeats, {os.cpu_count()} cores; load average before {load0[0]:.1f}/{load0[1]:.1f}, after "
          f"{os.getloadavg()[0]:.1f}/{os.getloadavg()[1]:.1f}")
    print("run | median s | views/s | CPU s per view (views) | driver CPU s per view | peak RSS per "
          "worker MB | same files as serial")
    print("--- | --- | --- | --- | --- | --- | ---")
    for k in runs:
        print(f"{k} | {med[k]:.1f} | {args.views / med[k]:.3f} | {statistics.median(cpu[k]):.2f} | "
              f"{statistics.median(driver[k]):.3f} | {max(mem[k]):.0f} | {same[k]}")
    one, many = med["workers 1"], med[f"workers {args.workers}"]
    print(f"throughput workers {args.workers} / workers 1: {one / many:.2f}x (target >= 1.8x)")
    b1, bn = statistics.median(bound["workers 1"]), statistics.median(bound[f"workers {args.workers}"])
    print(f"CPU-bound estimate (driver CPU + busiest worker's CPU per pass; worker start-up and idle at "
          f"the pass barrier not counted): workers 1 {b1:.1f} s, workers {args.workers} {bn:.1f} s, "
          f"{b1 / bn:.2f}x")
    if cluster is not None:
        r = med["ray 2 nodes x 1 cpu"]
        print(f"ray overhead vs workers {args.workers}: {100 * (r / many - 1):+.1f} % (target <= 10 %)")


if __name__ == "__main__":
    main()
