"""`gomvs import`: MVSNet layouts (DTU, BlendedMVS, K at another resolution) and COLMAP models, against GT."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner
from helpers import write_colmap_model, ws_digest

from gomvs_cli.main import cli
from pipelines.io import read_cam, read_pair, read_pfm
from pipelines.workspace import Workspace


# ----------------------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    from pipelines.synth import render_scene

    return render_scene(tmp_path_factory.mktemp("synth") / "scene", kind="object", views=6, size=(160, 120), seed=3,
                        points=20_000)


def gomvs(*args: str):
    return CliRunner().invoke(cli, ["-q", *map(str, args)])



def assert_cams_equal(ws: Path, scene: Path, atol_K=1e-6, atol_E=1e-6, scale=1.0):
    w = Workspace(ws)
    for v in w.view_ids():
        got, gt = w.camera(v), read_cam(scene / "cams" / f"{v:08d}_cam.txt")
        np.testing.assert_allclose(got.extrinsic, gt.extrinsic, atol=atol_E)
        np.testing.assert_allclose(got.K[:2], gt.K[:2] * scale, atol=atol_K)


def one_error_line(result) -> str:
    assert result.exit_code != 0, result.output
    lines = [ln for ln in result.output.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), result.output
    return lines[0]


# ----------------------------------------------------------------------------------------- MVSNet layout
def test_mvsnet_import_keeps_cameras_pairs_and_ranges(scene, tmp_path):
    r = gomvs("import", scene, "-w", tmp_path / "ws")
    assert r.exit_code == 0, r.output
    assert_cams_equal(tmp_path / "ws", scene)
    assert read_pair(tmp_path / "ws" / "pair.txt") == read_pair(scene / "pair.txt")
    w = Workspace(tmp_path / "ws")
    for v in w.view_ids():
        gt = read_cam(scene / "cams" / f"{v:08d}_cam.txt")
        got = w.camera(v)
        assert got.depth_range() == pytest.approx(gt.depth_range(), rel=1e-8)
        assert got.depth_interval == pytest.approx((got.depth_max - got.depth_min) / 192)
        assert np.array_equal(cv2.imread(str(w.image_path(v))), cv2.imread(str(scene / "images" / f"{v:08d}.png")))
    # Same input again: cache hit, nothing rewritten.
    before = ws_digest(tmp_path / "ws")
    assert gomvs("import", scene, "-w", tmp_path / "ws").exit_code == 0
    assert ws_digest(tmp_path / "ws") == before


def test_k_at_other_resolution_is_rescaled(scene, tmp_path):
    """DTU-style: cams carry K for full-resolution photos while the images are 2/5 the size."""
    src = tmp_path / "dtu_like"
    shutil.copytree(scene / "cams", src / "cams")
    shutil.copy(scene / "pair.txt", src / "pair.txt")
    (src / "images").mkdir()
    for p in sorted((scene / "images").glob("*.png")):
        img = cv2.imread(str(p))
        big = cv2.resize(img, (400, 300), interpolation=cv2.INTER_LINEAR)  # 160x120 -> 400x300 = 5/2
        cv2.imwrite(str(src / "images" / p.name), big)
    r = gomvs("import", src, "-w", tmp_path / "ws")
    assert r.exit_code == 0, r.output
    # K was made for 160x120; beside a 400x300 image it must be scaled by exactly 5/2.
    assert_cams_equal(tmp_path / "ws", scene, atol_K=1e-6, scale=2.5)


def test_blendedmvs_layout_and_pairs_from_frusta(scene, tmp_path):
    """blended_images/ with *_masked files and no pair.txt: pairs are computed from the cameras."""
    src = tmp_path / "bmvs"
    shutil.copytree(scene / "cams", src / "cams")
    (src / "blended_images").mkdir()
    for p in sorted((scene / "images").glob("*.png")):
        img = cv2.imread(str(p))
        cv2.imwrite(str(src / "blended_images" / (p.stem + ".jpg")), img, [cv2.IMWRITE_JPEG_QUALITY, 95])
        cv2.imwrite(str(src / "blended_images" / (p.stem + "_masked.jpg")), img * 0)
    r = gomvs("import", src, "-w", tmp_path / "ws", "--num-src", "3")
    assert r.exit_code == 0, r.output
    got, gt = read_pair(tmp_path / "ws" / "pair.txt"), read_pair(scene / "pair.txt")
    assert sorted(got) == sorted(gt) and all(len(s) == 3 for s in got.values())
    # The best computed source of each view is one of the GT pair file's three best.
    hits = [got[v][0][0] in [s for s, _ in gt[v][:3]] for v in got]
    assert np.mean(hits) >= 0.8, (got, gt)
    w = Workspace(tmp_path / "ws")
    assert all(w.image_path(v).suffix == ".jpg" for v in w.view_ids())
    assert_cams_equal(tmp_path / "ws", scene)


def test_dtu_scan24(shared_dir, tmp_path):
    src = shared_dir / "data" / "dtu-scan24-crop384"
    if not src.is_dir():
        pytest.skip("dtu-scan24-crop384 absent")
    r = gomvs("import", src, "-w", tmp_path / "ws")
    assert r.exit_code == 0, r.output
    w = Workspace(tmp_path / "ws")
    assert len(w.view_ids()) == 49
    for v in (0, 17, 48):  # K already fits the 384x384 crop: unchanged
        np.testing.assert_allclose(w.camera(v).K, read_cam(src / "cams" / f"{v:08d}_cam.txt").K, atol=1e-6)
    assert w.pairs() == read_pair(src / "pair.txt")


# ----------------------------------------------------------------------------------------- COLMAP model
@pytest.mark.parametrize("model,binary", [("PINHOLE", False), ("OPENCV", True)])
def test_colmap_model_import(scene, tmp_path, model, binary):
    src = write_colmap_model(scene, tmp_path / "eth3d_like", model, binary)
    r = gomvs("import", src, "-w", tmp_path / "ws")
    assert r.exit_code == 0, r.output
    w = Workspace(tmp_path / "ws")
    assert w.view_ids() == list(range(6))
    # OPENCV with zero distortion goes through COLMAP's undistortion, which may crop a border.
    tol = 1e-6 if model == "PINHOLE" else 1.0
    assert_cams_equal(tmp_path / "ws", scene, atol_K=tol, atol_E=1e-6)
    for v in w.view_ids():
        img = cv2.imread(str(w.image_path(v)))
        cam = w.camera(v)
        assert abs(cam.K[0, 2] - (img.shape[1] - 1) / 2) < 1.0  # K sits at the image beside it
        # Every GT depth of the view lies inside the range it was given.
        d = read_pfm(scene / "gt" / "depth" / f"{v:08d}.pfm")
        lo, hi = cam.depth_range()
        assert np.mean((d[d > 0] >= lo) & (d[d > 0] <= hi)) >= 0.99
        # Pairs: the best source is a real neighbour (among the GT pair file's best three).
    got, gt = w.pairs(), read_pair(scene / "pair.txt")
    assert np.mean([got[v][0][0] in [s for s, _ in gt[v][:3]] for v in got]) >= 0.8


# ----------------------------------------------------------------------------------------- bad input
@pytest.fixture
def good_ws(scene, tmp_path) -> Path:
    ws = tmp_path / "ws"
    assert gomvs("import", scene, "-w", ws).exit_code == 0
    return ws


def _broken_copy(scene: Path, dst: Path) -> Path:
    shutil.copytree(scene, dst, ignore=shutil.ignore_patterns("gt"))
    return dst


@pytest.mark.parametrize("breakage,needle", [
    ("cam_matrix", "malformed cam file"),
    ("cam_depth", "depth line"),
    ("pair_short", "malformed pair file"),
    ("pair_foreign", "no cam file"),
    ("image_missing", "no image for view"),
])
def test_bad_mvsnet_scene_leaves_workspace(scene, tmp_path, good_ws, breakage, needle):
    src = _broken_copy(scene, tmp_path / "bad")
    cam = src / "cams" / "00000002_cam.txt"
    lines = cam.read_text().splitlines()
    if breakage == "cam_matrix":
        lines[2] = "0.1 0.2"
        cam.write_text("\n".join(lines))
    elif breakage == "cam_depth":
        cam.write_text("\n".join(lines[:10] + ["near far"]))
    elif breakage == "pair_short":
        (src / "pair.txt").write_text((src / "pair.txt").read_text().rsplit("\n", 3)[0])
    elif breakage == "pair_foreign":
        (src / "pair.txt").write_text((src / "pair.txt").read_text().replace("\n0\n", "\n99\n", 1))
    elif breakage == "image_missing":
        (src / "images" / "00000004.png").unlink()
    before = ws_digest(good_ws)
    line = one_error_line(gomvs("import", src, "-w", good_ws))
    assert needle in line
    assert ws_digest(good_ws) == before


def test_missing_and_unrecognised_scene(tmp_path, good_ws):
    before = ws_digest(good_ws)
    assert "not found" in one_error_line(gomvs("import", tmp_path / "nope", "-w", good_ws))
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "readme.txt").write_text("hello")
    assert "neither an MVSNet-layout scene" in one_error_line(gomvs("import", tmp_path / "junk", "-w", good_ws))
    assert ws_digest(good_ws) == before


def test_corrupt_colmap_model(scene, tmp_path, good_ws):
    src = write_colmap_model(scene, tmp_path / "m", "PINHOLE", False, n_points=300)
    (src / "sparse" / "cameras.txt").write_text("# broken\n1 PINHOLE 160\n")
    before = ws_digest(good_ws)
    assert "COLMAP model" in one_error_line(gomvs("import", src, "-w", good_ws))
    assert ws_digest(good_ws) == before


def test_reconstruct_says_which_sfm_options_an_import_leaves_unused(scene, tmp_path, monkeypatch):
    """`gomvs reconstruct` on a folder that has cameras imports them: --intrinsics and
    --refine-intrinsics (SfM options) then change nothing, and one warning line says so (before:
    silently dropped). The chain is stopped at the import here; nothing else is run."""
    from pipelines.cameras import import_scene
    from pipelines.errors import GomvsError

    def stop(ws, conf, force=False):
        raise GomvsError("stopped at the import")

    monkeypatch.setattr(import_scene, "run", stop)
    r = gomvs("reconstruct", scene, "-w", tmp_path / "ws", "--intrinsics", "300,300,160,120", "--refine-intrinsics")
    text = " ".join(r.output.split())
    assert "stopped at the import" in text and "--intrinsics, --refine-intrinsics not used" in text, r.output
    r = gomvs("reconstruct", scene, "-w", tmp_path / "ws")
    assert "stopped at the import" in r.output and "not used" not in r.output, r.output
