"""CLI start-up: `gomvs --help`, `gomvs --version` and a fully cached `gomvs reconstruct` (issue #13,
case 12).

    python benchmarks/bench_cli.py                         # this tree
    python benchmarks/bench_cli.py --baseline /work/main   # and another checkout, interleaved

Each command runs in a fresh interpreter (PYTHONPATH = the tree) --repeats times, trees interleaved
so that load changes hit both alike; prints the median wall time per command and tree, their ratio,
and the load average before and after. Targets: --help <= 0.3 s, cached reconstruct <= 1 s.
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]


def timed(tree: Path, args: list[str]) -> tuple[float, float]:
    """(wall s, CPU s = user + sys of the child): CPU time barely depends on how loaded the machine is."""
    env = {**os.environ, "PYTHONPATH": str(tree)}  # and cwd: `python -m` puts the cwd first on sys.path
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "gomvs_cli.main", *args], env=env, check=True, cwd=tree,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", type=Path, help="another checkout to time the same way")
    ap.add_argument("--repeats", type=int, default=7)
    a = ap.parse_args()
    trees = {"this": HERE} | ({"baseline": a.baseline.resolve()} if a.baseline else {})
    with tempfile.TemporaryDirectory() as tmp:
        scene, ws = Path(tmp) / "scene", Path(tmp) / "ws"
        env = {**os.environ, "PYTHONPATH": str(HERE)}
        for cmd in (["synth", str(scene), "--views", "6", "--size", "160", "120", "--points", "1000"],
                    ["reconstruct", str(scene), "-w", str(ws), "--max-size", "160x120"]):
            subprocess.run([sys.executable, "-m", "gomvs_cli.main", "-q", *cmd], env=env, check=True)
        commands = {"--help": ["--help"], "--version": ["--version"],
                    "cached reconstruct": ["-q", "reconstruct", str(scene), "-w", str(ws), "--max-size",
                                           "160x120"]}
        load0 = Path("/proc/loadavg").read_text().split()[:3]
        times = {(c, t): [] for c in commands for t in trees}
        for _ in range(a.repeats):
            for c, args in commands.items():
                for t, tree in trees.items():
                    times[c, t].append(timed(tree, args))
        load1 = Path("/proc/loadavg").read_text().split()[:3]
    print(f"load average before {' '.join(load0)}, after {' '.join(load1)}; {a.repeats} runs each, medians")
    for k, what in ((0, "wall s"), (1, "CPU s (user+sys)")):
        print(f"\n{what:<20}" + "".join(f"{t:>12}" for t in trees) + ("    ratio" if len(trees) > 1 else ""))
        for c in commands:
            med = {t: statistics.median(x[k] for x in times[c, t]) for t in trees}
            row = f"{c:<20}" + "".join(f"{med[t]:>12.3f}" for t in trees)
            if len(trees) > 1:
                row += f"    {med['baseline'] / med['this']:.1f}x"
            print(row)


if __name__ == "__main__":
    main()
