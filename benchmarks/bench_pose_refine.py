"""`gomvs import --refine-poses` on synthetic scenes whose cams are perturbed by a known amount.

Each scene (every kind, a few seeds) is rendered, its cams perturbed (each view rotated by --deg about
a random axis and its centre moved by --rel x its median depth in a random direction), then imported
as given and with --refine-poses. Printed per scene:

  px given/refined     median pixel distance between where the true cams and the imported ones
                       project the true surface (every view's GT depth, back-projected), as imported
  rel given/refined    the same after the best similarity onto the true cams (the error of the cams
                       relative to each other: what depth sees; the rest is the gauge, which the
                       similarity to the perturbed centres leaves at about their mean error)
  err px               reprojection error of the refinement's tracks, given -> refined poses
  w1% given/refined    GT pixels within 1 % of the one-pass sweep's depth (classic-sweep) on 2 views
  s                    seconds of the refinement (features, matching, adjustment)

    python benchmarks/bench_pose_refine.py                      # object, street, room; seeds 8801-8802
    python benchmarks/bench_pose_refine.py --kinds room --seeds 8805 --deg 1.0 --rel 0.02
    python benchmarks/bench_pose_refine.py --dtu --deg 0.3 --rel 0.005   # real images, exact cams perturbed

--dtu: ../shared/data/dtu-scan24-masks (20 real views, calibrated cams) with its cams perturbed the
same way; without GT depth the displacement is measured on points sampled in the inner half of the
object's bounding sphere (meta.json), and no depth is computed.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from pipelines import log  # noqa: E402
from pipelines.cameras import import_scene  # noqa: E402
from pipelines.cameras.pose_eval import aligned, depth_within, displacement, perturbed, project_gap  # noqa: E402
from pipelines.depth import stage as depth_stage  # noqa: E402
from pipelines.io import read_cam, write_cam  # noqa: E402
from pipelines.synth import render_scene  # noqa: E402
from pipelines.workspace import Workspace  # noqa: E402


def perturb(true: Path, out: Path, n: int, deg: float, rel: float, seed: int) -> None:
    shutil.rmtree(out, ignore_errors=True)
    shutil.copytree(true, out, ignore=shutil.ignore_patterns("gt"))
    rng = np.random.default_rng(seed)
    for v in range(n):
        c = read_cam(true / "cams" / f"{v:08d}_cam.txt")
        write_cam(out / "cams" / f"{v:08d}_cam.txt", perturbed(c, rng, deg, rel))


def dtu(args) -> None:
    """The --dtu run (see the module doc)."""
    scene = REPO.parent / "shared" / "data" / "dtu-scan24-masks"
    if not scene.is_dir():
        scene = Path("/work/shared/data/dtu-scan24-masks")
    root = Path(args.cache)
    bad = root / f"dtu-perturbed-{args.deg}-{args.rel}"
    shutil.rmtree(bad, ignore_errors=True)
    bad.mkdir(parents=True)
    (bad / "images").symlink_to(scene / "images")  # read only: the import copies the images
    (bad / "cams").mkdir()
    ids = sorted(int(p.name[:8]) for p in (scene / "cams").glob("*_cam.txt"))
    rng = np.random.default_rng(1)
    true = [read_cam(scene / "cams" / f"{v:08d}_cam.txt") for v in ids]
    for v, c in zip(ids, true):
        write_cam(bad / "cams" / f"{v:08d}_cam.txt", perturbed(c, rng, args.deg, args.rel))
    meta = json.loads((scene / "meta.json").read_text())
    u = rng.normal(size=(3000, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    X = (np.array(meta["center"]) + u * 0.5 * meta["radius"] * rng.uniform(0, 1, (3000, 1)) ** (1 / 3)).T

    def disp(cams, align):
        if align:
            cams = aligned(cams, true)
        return float(np.median(np.concatenate([project_gap(a, b, X) for a, b in zip(true, cams)])))

    out = {}
    for mode in ("given", "refined"):
        wsp = root / f"ws-{bad.name}-{mode}"
        shutil.rmtree(wsp, ignore_errors=True)
        w = Workspace(wsp)
        import_scene.run(w, import_scene.ImportConf(scene=bad, refine_poses=mode == "refined"))
        cams = [w.camera(v) for v in ids]
        out[mode] = disp(cams, False), disp(cams, True)
    m = w.manifest("sfm")["refine_poses"]
    print(f"DTU scan 24, cams perturbed {args.deg} deg / {100 * args.rel:.1f} % of the depth: px "
          f"{out['given'][0]:.2f} -> {out['refined'][0]:.2f}, relative {out['given'][1]:.2f} -> "
          f"{out['refined'][1]:.2f}; reprojection error {m['error_given_px']:.3f} -> "
          f"{m['error_after_px']:.3f} px in {m['rounds']} rounds, applied {m['applied']}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--kinds", default="object,street,room")
    ap.add_argument("--seeds", default="8801,8802")
    ap.add_argument("--views", type=int, default=10)
    ap.add_argument("--size", type=int, nargs=2, default=(320, 240), metavar=("W", "H"))
    ap.add_argument("--deg", type=float, default=0.5, help="rotation of each perturbed cam (degrees)")
    ap.add_argument("--rel", type=float, default=0.01,
                    help="centre move of each perturbed cam, x its median depth")
    ap.add_argument("--no-depth", action="store_true", help="skip the depth comparison")
    ap.add_argument("--dtu", action="store_true", help="the real DTU views instead of synthetic scenes")
    ap.add_argument("--cache", default="/tmp/bench_pose_refine")
    ap.add_argument("--json", help="also write the rows here")
    args = ap.parse_args()
    log.setup(quiet=True)
    if args.dtu:
        return dtu(args)
    root = Path(args.cache)
    rows = []
    print(f"perturbation {args.deg} deg, {100 * args.rel:.1f} % of the depth; {args.views} views "
          f"{args.size[0]}x{args.size[1]}")
    print(f"{'scene':<22}{'px given':>9}{'refined':>8}{'rel given':>10}{'refined':>8}{'err px':>14}"
          f"{'w1% given':>10}{'refined':>8}{'s':>6}")
    for kind in args.kinds.split(","):
        for seed in map(int, args.seeds.split(",")):
            name = f"{kind}-s{seed}-{args.size[0]}x{args.size[1]}-v{args.views}"
            true = root / name
            if not (true / "gt" / "scene.json").exists():
                render_scene(true, kind=kind, views=args.views, size=tuple(args.size), seed=seed, points=2000)
            bad = root / f"{name}-perturbed-{args.deg}-{args.rel}"
            perturb(true, bad, args.views, args.deg, args.rel, seed)
            wss = {}
            for mode in ("given", "refined"):
                wsp = root / f"ws-{bad.name}-{mode}"
                shutil.rmtree(wsp, ignore_errors=True)
                wss[mode] = Workspace(wsp)
                t0 = time.perf_counter()
                import_scene.run(wss[mode],
                                 import_scene.ImportConf(scene=bad, refine_poses=mode == "refined"))
                secs = time.perf_counter() - t0
            rec = wss["refined"].manifest("sfm")["refine_poses"]
            cams = {m: [w.camera(v) for v in range(args.views)] for m, w in wss.items()}
            r = {"scene": name, "px_given": displacement(true, cams["given"], False),
                 "px_refined": displacement(true, cams["refined"], False),
                 "rel_given": displacement(true, cams["given"], True),
                 "rel_refined": displacement(true, cams["refined"], True),
                 "err_given": rec["error_given_px"], "err_refined": rec["error_after_px"],
                 "applied": rec["applied"], "seconds": secs}
            if not args.no_depth:
                conf = depth_stage.DepthConf(method="classic-sweep", device="cpu", num_views=4, views=[0, 3])
                for m, w in wss.items():
                    depth_stage.run(w, conf)
                    r[f"w1_{m}"] = depth_within(w, true, [0, 3])
            rows.append(r)
            err = f"{r['err_given']:.2f}->{r['err_refined']:.2f}" + ("" if r["applied"] else "*")
            print(f"{name:<22}{r['px_given']:>9.2f}{r['px_refined']:>8.2f}{r['rel_given']:>10.2f}"
                  f"{r['rel_refined']:>8.2f}{err:>14}{r.get('w1_given', float('nan')):>10.3f}"
                  f"{r.get('w1_refined', float('nan')):>8.3f}"
                  f"{r['seconds']:>6.1f}", flush=True)
    med = {k: float(np.median([r[k] for r in rows])) for k in ("px_given", "px_refined", "rel_given",
                                                               "rel_refined")}
    print(f"medians: px {med['px_given']:.2f} -> {med['px_refined']:.2f} "
          f"({med['px_given'] / med['px_refined']:.1f}x), relative {med['rel_given']:.2f} -> "
          f"{med['rel_refined']:.2f} ({med['rel_given'] / med['rel_refined']:.1f}x)"
          "  (* = refinement not applied: under 20 % less error)")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
