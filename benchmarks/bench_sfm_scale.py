"""How far SfM goes on one machine: the retrieval matcher and the global mapper at 500+ views.

    nice -n 10 python benchmarks/bench_sfm_scale.py --views 500 --size 320 240
    python benchmarks/bench_sfm_scale.py --views 100 --mapper incremental   # the other mapper

Renders one synthetic scene with N cameras (small images keep the render and the features cheap),
runs `gomvs sfm` on it with the chosen matcher and mapper, and prints per-step wall time, the
registered views, the peak RSS of the COLMAP child processes and of this process, and the load
average (the machine is shared: read times as an order of magnitude).
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipelines import log  # noqa: E402
from pipelines.cameras.sfm import SfmConf, run  # noqa: E402
from pipelines.synth import render_scene  # noqa: E402
from pipelines.workspace import Workspace  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--views", type=int, default=500)
    ap.add_argument("--size", type=int, nargs=2, default=[320, 240])
    ap.add_argument("--kind", default="street", help="street: a long scene, so most pairs do not overlap")
    ap.add_argument("--matcher", default="retrieval")
    ap.add_argument("--mapper", default="global")
    ap.add_argument("--threads", type=int, default=-1)
    ap.add_argument("--keep", type=Path, default=None,
                    help="keep the scene and workspace here; a rerun with the same --keep reuses the "
                         "rendered scene and resumes the COLMAP steps an interrupted run finished")
    args = ap.parse_args()
    log.setup(quiet=True)
    with tempfile.TemporaryDirectory() as tmp:
        root = args.keep or Path(tmp)
        t0 = time.perf_counter()
        scene = root / "scene"
        if len(list((scene / "images").glob("*"))) == args.views:  # --keep: rendered by an earlier run
            print(f"reusing the {args.views} views rendered in {scene}", flush=True)
        else:
            scene = render_scene(scene, kind=args.kind, views=args.views, size=tuple(args.size), seed=0,
                                 points=20_000)
            render_s = time.perf_counter() - t0
            print(f"rendered {args.views} views {args.size[0]}x{args.size[1]} in {render_s:.0f} s",
                  flush=True)
        ws = Workspace(root / "ws")
        t1 = time.perf_counter()
        run(ws, SfmConf(images=scene / "images", matcher=args.matcher, mapper=args.mapper,
                        num_threads=args.threads))
        total = time.perf_counter() - t1
        m = ws.manifest("sfm")
        child = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
        own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        steps = ", ".join(f"{k} {v:.0f} s" for k, v in m.get("step_seconds", {}).items())
        print(f"views {args.views} | matcher {m['options']['matcher']} | mapper {args.mapper} | registered "
              f"{m['registered']}/{args.views} | sfm {total:.0f} s ({steps}) | peak COLMAP child "
              f"{child:.0f} MB | peak self {own:.0f} MB | load {os.getloadavg()[0]:.1f} on "
              f"{os.cpu_count()} cores")


if __name__ == "__main__":
    main()
