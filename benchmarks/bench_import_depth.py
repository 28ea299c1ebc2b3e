"""Fusing depth maps made elsewhere: `gomvs import` + `gomvs fuse --dynamic`, accuracy against GT.

Usage:
    python benchmarks/bench_import_depth.py                      # object, street, room; 8 views 320x240
    python benchmarks/bench_import_depth.py --kinds room --views 12 --size 480x360
    python benchmarks/bench_import_depth.py --repo /work/main    # another checkout (the baseline)

For each synthetic scene kind, the GT depth with 0.3 % relative noise (+ 5 % low-confidence outliers
in the release layout) is written as the GoMVS release's test output at full and at half resolution
(cams with the release's '0 0 0 0' depth line), and as a COLMAP dense workspace (geometric maps, full
resolution, no confidence). Printed per case: import and fuse seconds, points, the fused cloud's
distance to the GT mesh (median and 90th percentile, in units of the noise: median GT depth x 0.003),
and completeness (share of GT surface seen by >= 2 views with a point within 4 x noise + one depth
sample's footprint).
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repo", type=Path, default=HERE)
    ap.add_argument("--kinds", default="object,street,room")
    ap.add_argument("--views", type=int, default=8)
    ap.add_argument("--size", default="320x240")
    ap.add_argument("--seed", type=int, default=5)
    args = ap.parse_args()
    sys.path[:0] = [str(args.repo), str(HERE / "tests")]
    from click.testing import CliRunner
    from depth_layouts import (
        SIGMA,
        colmap_dense,
        completeness,
        footprint,
        mesh_distance,
        release_output,
        scale_of,
    )

    from gomvs_cli.main import cli
    from pipelines.io import read_ply
    from pipelines.synth import render_scene

    def gomvs(*a):
        t = time.perf_counter()
        r = CliRunner().invoke(cli, ["-q", *map(str, a)])
        return r, time.perf_counter() - t

    w, h = (int(v) for v in args.size.split("x"))
    print(f"repo {args.repo}  load {open('/proc/loadavg').read().split()[:3]}  {args.views} views {w}x{h}")
    print(f"{'scene':8} {'layout':14} {'import s':>8} {'fuse s':>7} {'points':>8} {'med/noise':>9} "
          f"{'p90/noise':>9} {'compl':>6}")
    for kind in args.kinds.split(","):
        with tempfile.TemporaryDirectory() as tmp:
            tmp = Path(tmp)
            scene = render_scene(tmp / "scene", kind=kind, views=args.views, size=(w, h), seed=args.seed,
                                 points=100_000)
            noise = SIGMA * scale_of(scene)
            for name, step in (("release", 1), ("release-half", 2), ("colmap", 1)):
                src = (colmap_dense(scene, tmp / name) if name == "colmap"
                       else release_output(scene, tmp / name, step))
                ws = tmp / f"ws-{name}"
                r, t_imp = gomvs("import", src, "-w", ws)
                if r.exit_code != 0:
                    print(f"{kind:8} {name:14} import failed: {r.output.strip()[:90]}")
                    continue
                r, t_fuse = gomvs("fuse", "-w", ws, "--dynamic")
                if r.exit_code != 0:
                    print(f"{kind:8} {name:14} {t_imp:8.2f} fuse failed: {r.output.strip()[:80]}")
                    continue
                xyz = read_ply(ws / "fused.ply")["xyz"]
                d = mesh_distance(scene, xyz)
                comp = completeness(scene, xyz, 4 * noise + footprint(scene, step))
                print(f"{kind:8} {name:14} {t_imp:8.2f} {t_fuse:7.2f} {len(xyz):8d} "
                      f"{np.median(d) / noise:9.3f} {np.percentile(d, 90) / noise:9.3f} {comp:6.3f}")
                shutil.rmtree(ws, ignore_errors=True)


if __name__ == "__main__":
    main()
