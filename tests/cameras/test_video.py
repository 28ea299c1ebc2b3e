"""Cameras from video frames (issue 14.5): the depth scale after aligning SfM to the true cameras.

A forward-moving hand-held sequence constrains focal length and radial distortion badly (both
only scale the radial image flow). The check is the one a user of the depth maps cares about:
after a similarity alignment on the camera centres, SfM's sparse points must have the true depth
in every view (a 0.8x depth map is a scale error, whatever the reprojection error says).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest
from click.testing import CliRunner

from gomvs_cli.main import cli
from pipelines.cameras.colmap_worker import decide_distortion
from pipelines.io import read_cam, read_pfm


def umeyama(src, dst):
    ms, md = src.mean(0), dst.mean(0)
    U, D, Vt = np.linalg.svd((dst - md).T @ (src - ms) / len(src))
    E = np.eye(3)
    E[2, 2] = np.sign(np.linalg.det(U) * np.linalg.det(Vt))
    R = U @ E @ Vt
    s = np.trace(np.diag(D) @ E) / ((src - ms) ** 2).sum(1).mean()
    return s, R, md - s * R @ ms


def depth_scale(ws: Path, scene: Path, gt_depth) -> tuple[np.ndarray, float]:
    """Per-view median of (aligned SfM depth / true depth) at the sparse points, and f_est / f_true."""
    names = json.loads((ws / "sfm" / "names.json").read_text())
    rec = pycolmap.Reconstruction(str(ws / "sfm" / "undistorted" / "sparse"))
    by_name = {rec.image(i).name: rec.image(i) for i in rec.reg_image_ids()}
    views = sorted(names.items())
    est = [read_cam(ws / "cams" / f"{v}_cam.txt") for v, _ in views]
    gt = [read_cam(scene / "cams" / f"{Path(n).stem}_cam.txt") for _, n in views]
    s, R, t = umeyama(np.array([c.center for c in est]), np.array([c.center for c in gt]))
    ratios = []
    for (_, n), g in zip(views, gt):
        im = by_name[n]
        P = np.array([rec.points3D[p.point3D_id].xyz for p in im.points2D if p.has_point3D()])
        pc = ((s * (R @ P.T)).T + t) @ g.extrinsic[:3, :3].T + g.extrinsic[:3, 3]
        uv = pc @ g.K.T
        u, w = np.round(uv[:, 0] / uv[:, 2]).astype(int), np.round(uv[:, 1] / uv[:, 2]).astype(int)
        d = gt_depth(Path(n).stem)
        ok = (pc[:, 2] > 0) & (u >= 0) & (w >= 0) & (u < d.shape[1]) & (w < d.shape[0])
        true = d[w[ok], u[ok]]
        seen = true > 0  # a view whose points all fall outside the true depth gives nan
        ratios.append(np.median(pc[ok, 2][seen] / true[seen]) if seen.any() else np.nan)
    return np.array(ratios), est[0].K[0, 0] / gt[0].K[0, 0]


def test_forward_video_with_known_camera_keeps_the_depth_scale(tmp_path):
    """A forward walk, matched sequentially, with the camera given: every view's depth within 3 %
    after aligning the centres (conventions of undistortion, alignment and depth are right).
    Without --intrinsics this sequence is ill-posed (focal length and depth trade off, 1.29x f and
    0.66-0.79x depth measured); the README says so."""
    from pipelines.synth import render_scene

    scene = render_scene(tmp_path / "scene", kind="object", views=12, size=(400, 300), seed=1, path="forward",
                         points=1000)
    K = read_cam(scene / "cams" / "00000000_cam.txt").K
    r = CliRunner().invoke(cli, ["-q", "sfm", str(scene / "images"), "-w", str(tmp_path / "ws"), "--threads", "2",
                                 "--matcher", "sequential", "--overlap", "5",
                                 "--intrinsics", f"{K[0, 0]},{K[1, 1]},{K[0, 2]},{K[1, 2]}"])
    assert r.exit_code == 0, r.output
    ratios, f_ratio = depth_scale(tmp_path / "ws", scene, lambda stem: read_pfm(scene / "gt" / "depth" / f"{stem}.pfm"))
    assert len(ratios) == 12
    assert np.all(np.abs(ratios - 1) < 0.03), ratios
    assert abs(f_ratio - 1) < 1e-6


def _synthetic_model(k1: float, seed: int):
    """pycolmap's synthetic reconstruction (exact observations) with a SIMPLE_RADIAL camera of
    distortion k1, and a copy mapped as if the distortion had been held at zero."""
    pycolmap.set_random_seed(seed)
    o = pycolmap.SyntheticDatasetOptions()
    o.num_rigs, o.num_frames_per_rig, o.num_points3D = 1, 8, 300
    o.camera_params = [1000.0, 512.0, 384.0, k1]
    rec = pycolmap.synthesize_dataset(o)
    held = pycolmap.Reconstruction(rec)
    for cam in held.cameras.values():
        p = np.array(cam.params)
        p[3] = 0.0
        cam.params = p
    ba = pycolmap.BundleAdjustmentOptions()
    ba.refine_extra_params = False
    pycolmap.bundle_adjustment(held, ba)
    return held


def test_distortion_kept_only_when_it_explains_the_images():
    real, _ = decide_distortion(_synthetic_model(-0.08, 1))
    info = decide_distortion(_synthetic_model(-0.08, 1))[1]
    assert info["kept"] and info["error_free"] < 0.2 * info["error_held"]
    assert abs(list(real.cameras.values())[0].params[3] + 0.08) < 0.01  # the lens's k1, recovered
    none, info = decide_distortion(_synthetic_model(0.0, 2))
    assert not info["kept"] and list(none.cameras.values())[0].params[3] == 0.0


HOLO = Path(__file__).resolve().parents[3] / "shared" / "data" / "hololens-office-video"


@pytest.mark.shared
@pytest.mark.slow
def test_hololens_video_depth_scale(tmp_path):
    """The real hand-held video: before, SfM made f 33 % too long with k1 = 0.26 and every depth
    0.8x the sensor's; now the focal length is within 8 % and the median depth within 15 %."""
    if not HOLO.is_dir():
        pytest.skip("../shared/data/hololens-office-video absent")
    images = tmp_path / "images"
    shutil.copytree(HOLO / "images", images)
    r = CliRunner().invoke(cli, ["-q", "sfm", str(images), "-w", str(tmp_path / "ws"), "--threads", "2"])
    assert r.exit_code == 0, r.output

    def sensor(stem):
        return cv2.imread(str(HOLO / "gt_depth" / f"{stem}.png"), cv2.IMREAD_UNCHANGED).astype(float) / 1000

    ratios, f_ratio = depth_scale(tmp_path / "ws", HOLO, sensor)
    ratios = ratios[np.isfinite(ratios)]
    assert len(ratios) >= 10 and abs(np.median(ratios) - 1) < 0.15, ratios
    assert abs(f_ratio - 1) < 0.08, f_ratio
