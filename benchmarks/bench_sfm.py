"""SfM time and peak memory on synthetic scenes (16 and 64 views at 640x480 by default).

    python benchmarks/bench_sfm.py                    # 16 and 64 views, all cores
    python benchmarks/bench_sfm.py --views 16 --threads 2

Each row: views, matcher chosen, registered views, wall time per step and in all, peak RSS of the
COLMAP child processes and of this process, and pose accuracy against the rendered ground truth
(median rotation error, median centre error in % of the scene extent, after a similarity
alignment). Timings on a shared machine are noisy: read them as ratios.
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipelines import log  # noqa: E402
from pipelines.cameras.sfm import SfmConf, run  # noqa: E402
from pipelines.io import read_cam  # noqa: E402
from pipelines.synth import render_scene  # noqa: E402
from pipelines.workspace import Workspace  # noqa: E402


def accuracy(ws: Path, scene: Path) -> tuple[float, float]:
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # test_sfm's own `helpers` import
    from tests.cameras.test_sfm import pose_errors, workspace_poses

    est, names = workspace_poses(ws)
    gt = [read_cam(scene / "cams" / f"{Path(n).stem}_cam.txt") for n in names]
    extent = json.loads((scene / "gt" / "scene.json").read_text())["extent"]
    rot, cerr, _ = pose_errors(est, [(c.R, c.center) for c in gt], extent)
    return rot, 100 * cerr


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--views", type=int, nargs="+", default=[16, 64])
    ap.add_argument("--size", type=int, nargs=2, default=[640, 480])
    ap.add_argument("--kind", default="object")
    ap.add_argument("--threads", type=int, default=-1)
    args = ap.parse_args()
    log.setup(quiet=True)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in args.views:
            scene = render_scene(Path(tmp) / f"scene{n}", kind=args.kind, views=n, size=tuple(args.size),
                                 seed=0)
            ws = Path(tmp) / f"ws{n}"
            t0 = time.perf_counter()
            run(Workspace(ws), SfmConf(images=scene / "images", num_threads=args.threads))
            total = time.perf_counter() - t0
            t1 = time.perf_counter()
            run(Workspace(ws), SfmConf(images=scene / "images", num_threads=args.threads))  # cache hit
            hit = time.perf_counter() - t1
            m = Workspace(ws).manifest("sfm")
            rot, cerr = accuracy(ws, scene)
            child = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
            own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
            st = m["step_seconds"]
            rows.append((n, m["options"]["matcher"], f"{m['registered']}/{n}", st.get("features", 0),
                         st.get("matching", 0),
                         st.get("mapping", 0), st.get("undistort", 0), total, hit, child, own, rot, cerr))
    head = ("views", "matcher", "reg", "extract s", "match s", "map s", "undist s", "total s", "cache-hit s",
            "peak child MB", "peak self MB", "rot med deg", "centre med %")
    print(" | ".join(head))
    print(" | ".join("---" for _ in head))
    for r in rows:
        print(" | ".join(f"{v:.2f}" if isinstance(v, float) else str(v) for v in r))
    print("(peak child MB is the largest COLMAP child process so far; rows run in order)")


if __name__ == "__main__":
    main()
