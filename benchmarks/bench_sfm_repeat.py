"""`gomvs sfm` run several times on the same photos: is it repeatable, and what does that cost?

    python benchmarks/bench_sfm_repeat.py [--sets temple hololens] [--threads 2] [--repeat 3]
                                          [--code /path/to/other/checkout --code .]

Per photo set and checkout: each run's wall seconds, CPU seconds (user + system of the whole
``gomvs sfm`` process tree) and a digest of WS/cams, then one line: median wall and CPU seconds and
how many distinct cameras the runs gave (1: repeatable). Sets: ``temple`` (examples/temple, 16
photos 640x480: the example a new user runs first), ``hololens`` (../shared/data/hololens-office-video,
20 video frames 540x360, a weak-parallax video: the focal starts run). ``--code DIR`` (repeatable)
runs another checkout's code on the same photos, so before and after are one invocation; give the
code before ``repeatable`` as a git worktree (``git worktree add /tmp/before <commit>``).
"""

from __future__ import annotations

import argparse
import hashlib
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SETS = {"temple": ROOT / "examples" / "temple" / "images",
        "hololens": ROOT.parent / "shared" / "data" / "hololens-office-video" / "images"}


def cams_digest(ws: Path) -> str:
    h = hashlib.sha1()
    for p in sorted((ws / "cams").iterdir()):
        h.update(p.name.encode() + p.read_bytes())
    return h.hexdigest()[:8]


def run(code: Path, images: Path, ws: Path, threads: int) -> tuple[float, float]:
    """Wall and CPU seconds of one `gomvs sfm --force` in a fresh process (CPU: this child and its
    COLMAP children, from the rusage of waited-for children)."""
    env = {**os.environ, "PYTHONPATH": str(code)}
    cmd = [sys.executable, "-c", "from gomvs_cli.main import cli; cli()", "-q", "sfm", str(images), "-w",
           str(ws), "--threads", str(threads), "--force"]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    r = subprocess.run(cmd, env=env, cwd=code, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if r.returncode:
        raise RuntimeError((r.stdout + r.stderr).strip().splitlines()[-1][:160])
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sets", nargs="+", default=list(SETS), choices=list(SETS))
    ap.add_argument("--code", type=Path, action="append",
                    help="checkout(s) whose code runs (default: this one)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--keep", type=Path, help="keep the workspaces here")
    args = ap.parse_args()
    codes = [c.resolve() for c in (args.code or [ROOT])]
    root = args.keep or Path(tempfile.mkdtemp(prefix="bench_sfm_repeat-"))
    try:
        _bench(args, codes, root)
    finally:
        if not args.keep:  # full sfm workspaces, one per run: nothing of them is wanted after the table
            shutil.rmtree(root, ignore_errors=True)


def _bench(args, codes: list[Path], root: Path) -> None:
    print(f"load average before: {open('/proc/loadavg').read().split()[:3]}, sfm --threads {args.threads}")
    print("set | code | run | wall s | cpu s | cams")
    print("--- | --- | --- | --- | --- | ---")
    summary = []
    for name in args.sets:
        if not SETS[name].is_dir():
            print(f"{name} | skipped: {SETS[name]} absent")
            continue
        for code in codes:  # alternating would mix caches; each run is a fresh process with --force
            got = []
            for i in range(args.repeat):
                ws = root / f"{name}-{code.name}-{i}"
                try:
                    wall, cpu = run(code, SETS[name], ws, args.threads)
                except RuntimeError as e:
                    print(f"{name} | {code.name} | {i} | failed: {e}", flush=True)
                    continue
                got.append((wall, cpu, cams_digest(ws)))
                print(f"{name} | {code.name} | {i} | {wall:.1f} | {cpu:.1f} | {got[-1][2]}", flush=True)
            if got:
                summary.append(f"{name} {code.name}: {len(got)} runs, median wall "
                               f"{np.median([g[0] for g in got]):.1f} s, CPU "
                               f"{np.median([g[1] for g in got]):.1f} s, {len({g[2] for g in got})} "
                               "distinct cameras")
    print("\n".join(summary))
    print(f"load average after: {open('/proc/loadavg').read().split()[:3]}")


if __name__ == "__main__":
    main()
