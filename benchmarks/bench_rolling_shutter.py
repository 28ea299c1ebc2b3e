"""`gomvs import --rolling-shutter`: the readout estimate and the depth it gives, on synthetic hand-held
videos whose readout is known.

Each seed renders a forward walk that turns (``gomvs synth --path forward:pan=...``, exact cams and GT
depth), then gives every frame a rolling shutter: row y seen through the rotation it had at
t_y = readout (y / H - 1/2) frame steps, the turn per step read from the exact neighbouring poses
(:func:`pipelines.cameras.rolling_shutter.shear`, the model `--rolling-shutter` undoes; the travel
within a readout is left out, as the correction leaves it out). Printed per seed: the true readout,
the `auto` estimate, and with ``--depth`` the default depth method's per-pixel figures against the GT
imported as recorded (0), with the true readout and with `auto` (confident share, median error of the
confident depth, share within 1 % of all GT pixels).

    python benchmarks/bench_rolling_shutter.py --seeds 11050-11059 [--depth] [--readout 0.15]
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_mvs import conf_thresh, pixel_metrics, run_chain  # noqa: E402

from pipelines import io  # noqa: E402
from pipelines.cameras import rolling_shutter as rs  # noqa: E402
from pipelines.io.names import parse_id_list  # noqa: E402


def rs_scene(src: Path, out: Path, readout: float) -> Path:
    """A copy of synthetic scene ``src`` whose images have a rolling shutter of ``readout``."""
    if out.exists():
        shutil.rmtree(out)
    shutil.copytree(src, out, ignore=shutil.ignore_patterns("images"))
    (out / "images").mkdir()
    cams = sorted((src / "cams").glob("*_cam.txt"))
    C = [io.read_cam(c) for c in cams]
    turn = rs.angular_velocities([c.extrinsic for c in C])
    for v, c in enumerate(cams):
        p = next((src / "images").glob(c.name[:8] + ".*"))
        img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        cv2.imwrite(str(out / "images" / (c.name[:8] + ".png")), rs.shear(img, C[v].K, turn[v], readout))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", default="11000-11004")
    ap.add_argument("--readout", type=float, default=0.0, help="0: a readout per seed drawn from 0.05-0.3")
    ap.add_argument("--kind", default="room")
    ap.add_argument("--path", default="forward:pan=60,turn=40")
    ap.add_argument("--views", type=int, default=10)
    ap.add_argument("--size", type=int, nargs=2, default=(480, 360))
    ap.add_argument("--depth", action="store_true", help="also run the default depth method on 0 / true / auto")
    ap.add_argument("--cache", default="/tmp/bench_rs")
    args = ap.parse_args()
    from pipelines import log
    from pipelines.cameras import import_scene
    from pipelines.synth import render_scene
    from pipelines.workspace import Workspace

    log.setup(quiet=True)
    root = Path(args.cache)
    rows = []
    for seed in parse_id_list(args.seeds):
        readout = args.readout or round(float(np.random.default_rng(seed).uniform(0.05, 0.3)), 3)
        gs = root / f"gs-{seed}"
        if not (gs / "gt" / "scene.json").exists():
            render_scene(gs, kind=args.kind, views=args.views, size=tuple(args.size), seed=seed, path=args.path,
                         points=20_000)
        scene = rs_scene(gs, root / f"rs-{seed}-{readout}", readout)
        turn = rs.angular_velocities([io.read_cam(c).extrinsic for c in sorted((gs / "cams").glob("*_cam.txt"))])
        ws = root / f"ws-{seed}-{readout}-auto"
        import_scene.run(Workspace(ws), import_scene.ImportConf(scene=scene, rolling_shutter="auto"), force=True)
        est = json.loads((ws / "sfm" / "manifest.json").read_text())["rolling_shutter"]
        K = io.read_cam(next((gs / "cams").glob("*_cam.txt"))).K
        row = {"seed": seed, "readout": readout, "estimate": est["readout"], "epipolar_px": est["estimated"]["epipolar_px"],
               "shift_px": float(np.median([rs.largest_shift(K, w, readout) for w in turn]))}
        print(f"seed {seed}: readout {readout:.3f}, auto {est['readout']:.3f} (epipolar error {row['epipolar_px'][0]:.3f} "
              f"-> {row['epipolar_px'][1]:.3f} px), rows moved {row['shift_px']:.1f} px (median frame)", flush=True)
        if args.depth:
            views = sorted(int(p.name[:8]) for p in (gs / "cams").glob("*_cam.txt"))

            def gt(v, shape, gs=gs):
                return io.read_pfm(gs / "gt" / "depth" / f"{v:08d}.pfm").astype(np.float64)

            for name, r in (("as recorded", 0.0), ("true readout", readout), ("auto", "auto"), ("global shutter", None)):
                w = root / f"ws-{seed}-{readout}-{name.replace(' ', '')}"
                run_chain(gs if r is None else scene, w, "classic", fuse=False,
                          imp={} if r is None else {"rolling_shutter": r})
                m = pixel_metrics(w, gt, views, conf_thresh(w))
                row[name] = m
                print(f"  {name:<15} confident {m['cover']:.3f}, median {m['conf_med']:.2f} %, within 5 % "
                      f"{m['conf5']:.3f}, all GT px within 1 % {m['px1']:.3f}", flush=True)
        rows.append(row)
    err = np.array([r["estimate"] - r["readout"] for r in rows])
    print(f"\nauto - true readout over {len(rows)} seeds: median {np.median(err):+.3f}, "
          f"largest |error| {np.abs(err).max():.3f}")
    if args.depth:
        for name in ("as recorded", "true readout", "auto", "global shutter"):
            print(f"  {name:<15} median over seeds: confident {np.median([r[name]['cover'] for r in rows]):.3f}, "
                  f"median {np.median([r[name]['conf_med'] for r in rows]):.2f} %, within 5 % "
                  f"{np.median([r[name]['conf5'] for r in rows]):.3f}, within 1 % "
                  f"{np.median([r[name]['px1'] for r in rows]):.3f}")


if __name__ == "__main__":
    main()
