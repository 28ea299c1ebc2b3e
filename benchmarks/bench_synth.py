"""Synthetic scenes: render time per kind, and (with --sfm) whether COLMAP registers every view.

    python benchmarks/bench_synth.py                      # 16 views 640x480, seeds 0 1, render time
    python benchmarks/bench_synth.py --sfm --views 8      # + pycolmap SfM: registered views, rotation error

Prints one table row per (kind, seed). Timings on a shared machine are noisy: read them as ratios.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from pipelines import io
from pipelines.synth import KINDS, render_scene


def sfm_check(scene: Path, work: Path) -> tuple[int, int, float]:
    """Known-intrinsics pycolmap SfM on the photos: (registered, 3-D points, max relative rotation
    error vs GT in degrees)."""
    import pycolmap

    pycolmap.logging.minloglevel = 2
    K = io.read_cam(scene / "cams/00000000_cam.txt").K
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "PINHOLE"
    reader.camera_params = f"{K[0, 0]},{K[1, 1]},{K[0, 2]},{K[1, 2]}"
    ext = pycolmap.FeatureExtractionOptions()
    ext.num_threads, ext.max_image_size = 2, -1
    ext.sift.max_num_features = 4096
    db = work / "db.db"
    pycolmap.extract_features(db, scene / "images", camera_mode=pycolmap.CameraMode.SINGLE,
                              reader_options=reader, extraction_options=ext, device=pycolmap.Device.cpu)
    m = pycolmap.FeatureMatchingOptions()
    m.num_threads = 2
    pycolmap.match_exhaustive(db, matching_options=m, device=pycolmap.Device.cpu)
    opts = pycolmap.IncrementalPipelineOptions()
    opts.num_threads, opts.ba_refine_focal_length = 2, False
    (work / "sparse").mkdir()
    recs = pycolmap.incremental_mapping(db, scene / "images", work / "sparse", options=opts)
    if not recs:
        return 0, 0, float("nan")
    rec = max(recs.values(), key=lambda r: r.num_reg_images())
    ims = {rec.image(i).name: rec.image(i) for i in rec.reg_image_ids()}
    names = sorted(ims)
    gt = {n: io.read_cam(scene / "cams" / f"{Path(n).stem}_cam.txt").extrinsic[:3, :3] for n in names}
    Ra = ims[names[0]].cam_from_world().matrix()[:, :3]
    errs = [0.0]
    for n in names[1:]:
        rel = ims[n].cam_from_world().matrix()[:, :3] @ Ra.T
        rel_gt = gt[n] @ gt[names[0]].T
        errs.append(np.degrees(np.arccos(np.clip((np.trace(rel @ rel_gt.T) - 1) / 2, -1, 1))))
    return rec.num_reg_images(), rec.num_points3D(), float(max(errs))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--views", type=int, default=16)
    ap.add_argument("--size", type=int, nargs=2, default=(640, 480))
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--kinds", nargs="+", default=list(KINDS), choices=KINDS)
    ap.add_argument("--sfm", action="store_true", help="also run pycolmap SfM on the photos")
    args = ap.parse_args()
    head = (f"{'kind':8} {'seed':>4} {'views':>5} {'size':>9} {'wall s':>7} {'cpu s':>6} "
            f"{'cpu/view':>8} {'extent':>7}")
    if args.sfm:
        head += f" {'registered':>10} {'points':>7} {'rot err':>8}"
    print(head)
    for kind in args.kinds:
        for seed in args.seeds:
            with tempfile.TemporaryDirectory() as tmp:
                out = Path(tmp) / "scene"
                t, c = time.perf_counter(), time.process_time()
                render_scene(out, kind=kind, views=args.views, size=tuple(args.size), seed=seed)
                dt, dc = time.perf_counter() - t, time.process_time() - c
                extent = json.loads((out / "gt/scene.json").read_text())["extent"]
                row = (f"{kind:8} {seed:>4} {args.views:>5} {args.size[0]:>4}x{args.size[1]:<4} {dt:>7.1f} "
                       f"{dc:>6.1f} {dc / args.views:>8.2f} {extent:>7.1f}")
                if args.sfm:
                    work = Path(tmp) / "sfm"
                    work.mkdir()
                    reg, pts, err = sfm_check(out, work)
                    row += f" {f'{reg}/{args.views}':>10} {pts:>7} {err:>7.2f}°"
                print(row, flush=True)


if __name__ == "__main__":
    main()
