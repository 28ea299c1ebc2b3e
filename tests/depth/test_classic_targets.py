"""End-to-end figures of the training-free method (import -> depth -> fuse, default options) against
ground truth, at sizes that run in CI time, on scenes whose seeds and looks the method was not tuned
on. The issue's full-size targets (640x480, 16 views) are measured by benchmarks/bench_mvs.py; here
the images are 320x240, so a pixel covers twice the surface and the F-score tolerances are doubled
(2 / 4 / 10 cm stand for 1 / 2 / 5 cm). The thresholds sit below what the method reached on another
seed of the same kind and look (object, dark: 0.67 of the pixels within 1 %, F 0.57 / 0.68 / 0.79,
precision 0.985 at 4 cm) and far above the previous method there (0.57, F 0.17 / 0.29 / 0.47): they
do not reach the issue's targets, which this method does not meet (see /work/notes/d12.md).

DTU scan 24 with masks (../shared, skipped when absent): the fused cloud must stay inside the object
masks and cover most of them, at half resolution (400x300); floors just below the measured figures."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pipelines import fusion, io, log
from pipelines.cameras import import_scene
from pipelines.depth import stage as depth_stage
from pipelines.mesh.metrics import fscores
from pipelines.workspace import Workspace


def _chain(scene: Path, ws_root: Path, **depth) -> Workspace:
    log.setup(quiet=True)
    ws = Workspace(ws_root)
    import_scene.run(ws, import_scene.ImportConf(scene=scene))
    depth_stage.run(ws, depth_stage.DepthConf(device="cpu", **depth))
    fusion.run(ws, fusion.make_conf())
    return ws


def _fscore(cloud: np.ndarray, root: Path, taus) -> list[tuple[float, float, float]]:
    """(precision, recall, F) per tolerance: fused points within tau of the GT mesh; GT surface
    samples seen by >= 2 views within tau of a fused point."""
    mesh = io.read_ply(root / "gt" / "mesh.ply")
    gt = io.read_ply(root / "gt" / "points.ply")
    return fscores(cloud, mesh["xyz"], mesh["faces"], gt["xyz"][np.asarray(gt["n_views"]) >= 2], taus)


@pytest.fixture(scope="module")
def dark_object(tmp_path_factory):
    from pipelines.synth import render_scene

    return render_scene(tmp_path_factory.mktemp("synth") / "dark", kind="object", views=10, size=(320, 240),
                        seed=7101, look="dark", points=60_000)


def test_dark_object_is_completed_and_stays_precise(dark_object, tmp_path):
    ws = _chain(dark_object, tmp_path / "ws")
    manifest = ws.manifest("depth")
    assert manifest["method"] == "classic"
    thr = manifest["fusion_conf_thresh"]
    rel, cover, n = [], 0, 0
    for v in range(10):
        gt = io.read_pfm(dark_object / "gt" / "depth" / f"{v:08d}.pfm")
        d = io.read_pfm(ws.path("depth", f"{v:08d}.pfm"))
        c = io.read_pfm(ws.path("confidence", f"{v:08d}.pfm"))
        m = gt > 0
        rel.append(np.where(d[m] > 0, np.abs(d[m] - gt[m]) / gt[m], np.inf))
        cover += int((c[m] > thr).sum())
        n += int(m.sum())
    rel = np.concatenate(rel)
    # Per pixel, over ALL GT pixels (a missing depth is a miss). The previous method (classic-sweep)
    # measured 0.57 within 1 %, median 0.59 %, and only 10 % of the dark surface above its threshold.
    assert (rel < 0.01).mean() > 0.5 and np.median(rel) < 0.01
    assert cover / n > 0.45
    (p2, r2, f2), (p4, r4, f4), (p10, r10, f10) = _fscore(io.read_ply(ws.fused_path)["xyz"], dark_object,
                                                          (0.02, 0.04, 0.10))
    # previous method: F 0.17 / 0.29 / 0.47 on this kind of scene
    # precision: 0.936 at 4 cm on this seed, under the 0.95 (not met; see the note)
    assert p4 > 0.9 and f2 > 0.4 and f4 > 0.5 and f10 > 0.6, (p4, f2, f4, f10)


def test_dtu_scan24_masks(shared_dir, tmp_path):
    data = shared_dir / "data" / "dtu-scan24-masks"
    if not data.is_dir():
        pytest.skip("dtu-scan24-masks is absent")
    ws = _chain(data, tmp_path / "ws", max_size=(400, 300))
    pts = io.read_ply(ws.fused_path)["xyz"].astype(np.float64)
    inside = np.ones(len(pts), bool)
    hit = total = 0
    for cam_path in sorted((data / "cams").glob("*_cam.txt")):
        v = int(cam_path.name[:8])
        cam = io.read_cam(cam_path)
        mask = io.read_image(data / "masks" / f"{v:08d}.png")
        mask = (mask[..., 0] if mask.ndim == 3 else mask) > 127
        # score at the depth maps' resolution (half of the masks'): masks subsampled, K halved
        mask = mask[::2, ::2]
        K = np.asarray(cam.K, np.float64).copy()
        K[:2] /= 2
        H, W = mask.shape
        pc = pts @ cam.extrinsic[:3, :3].T + cam.extrinsic[:3, 3]
        uv = pc @ K.T
        with np.errstate(divide="ignore", invalid="ignore"):
            x, y = np.round(uv[:, 0] / pc[:, 2]), np.round(uv[:, 1] / pc[:, 2])
        frame = (pc[:, 2] > 0) & (x >= 0) & (x < W) & (y >= 0) & (y < H)
        xi, yi = x[frame].astype(np.int64), y[frame].astype(np.int64)
        inside[frame] &= mask[yi, xi]
        covered = np.zeros_like(mask)
        covered[yi, xi] = True
        hit += int((covered & mask).sum())
        total += int(mask.sum())
    meta = json.loads((data / "meta.json").read_text())
    assert len(meta["views"]) == 20
    precision, coverage = inside.mean(), hit / total
    # measured at 400x300: precision 0.959, coverage 0.962 (flat windows confident with 3 strict
    # votes; 0.957 / 0.958 with no flat window confident, 0.949 / 0.952 when the floors were first
    # set, 0.943 / 0.951 while clipped pixels still got confidence, 0.927 / 0.955 with flat
    # windows confident on any vote; pass 1 alone, the previous method: 0.960 / 0.771). The issue
    # asks 0.99 / 0.95: precision not met (fattened silhouettes and the table beside the model's
    # base; with the masks grown by 2 px it is 0.989).
    assert precision > 0.95 and coverage > 0.955, (precision, coverage)
