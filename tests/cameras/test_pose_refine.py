"""`gomvs import --refine-poses` (pipelines/cameras/pose_refine.py): imported poses bundle-adjusted
against the images' matches. A synthetic scene whose cams are perturbed by a known amount (0.5 deg,
1 % of the viewing distance per view): the refined cams must project the true surface closer to where
the true cams do, and the depth made through them must be closer to GT."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
from click.testing import CliRunner

from gomvs_cli.main import cli
from pipelines.cameras import pose_refine
from pipelines.cameras.import_scene import ImportConf, _key_options
from pipelines.cameras.pose_eval import depth_within, displacement, perturbed, rotation
from pipelines.depth import stage as depth_stage
from pipelines.io import read_cam, write_cam
from pipelines.workspace import Workspace

N, SIZE = 10, (320, 240)


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    """(true scene, the same scene with every cam perturbed: 0.5 deg, centre 1 % of the depth)."""
    from pipelines.synth import render_scene

    root = tmp_path_factory.mktemp("refine")
    true = render_scene(root / "true", kind="object", views=N, size=SIZE, seed=5, points=2000)
    bad = root / "perturbed"
    shutil.copytree(true, bad, ignore=shutil.ignore_patterns("gt"))
    rng = np.random.default_rng(7)
    for v in range(N):
        c = read_cam(true / "cams" / f"{v:08d}_cam.txt")
        write_cam(bad / "cams" / f"{v:08d}_cam.txt", perturbed(c, rng, 0.5, 0.01))
    return true, bad


def _gomvs(*args):
    return CliRunner().invoke(cli, ["-q", *map(str, args)])


def test_refined_poses_are_closer_to_the_truth_and_give_better_depth(scenes, tmp_path):
    true, bad = scenes
    for name, extra in (("given", []), ("refined", ["--refine-poses"])):
        r = _gomvs("import", bad, "-w", tmp_path / name, "--threads", 1, *extra)
        assert r.exit_code == 0, r.output
    given, refined = Workspace(tmp_path / "given"), Workspace(tmp_path / "refined")
    given_cams, refined_cams = [given.camera(v) for v in range(N)], [refined.camera(v) for v in range(N)]
    before, after = displacement(true, given_cams), displacement(true, refined_cams)
    rel_before, rel_after = displacement(true, given_cams, True), displacement(true, refined_cams, True)
    print(f"displacement {before:.2f} -> {after:.2f} px, relative {rel_before:.2f} -> {rel_after:.2f} px")
    # What stays as given is mostly the gauge: the similarity to the perturbed centres and
    # orientations carries their mean error (about 1/sqrt(views) of it).
    # Measured 2.98 -> 1.42 px as given, 2.42 -> 0.32 px relative; depth within 1 % 0.26 -> 0.74.
    assert before > 2.5 and after < before / 1.7, (before, after)
    assert rel_after < rel_before / 4, (rel_before, rel_after)
    m = refined.manifest("sfm")["refine_poses"]
    assert m["applied"] and m["refined_views"] == N and not m["held_views"]
    assert m["error_after_px"] < (1 - pose_refine.MIN_GAIN) * m["error_given_px"]
    for v in range(N):  # the given cams are kept beside, byte for byte what was imported
        kept = read_cam(refined.path("sfm", "given_cams", f"{v:08d}_cam.txt"))
        np.testing.assert_allclose(kept.extrinsic, read_cam(bad / "cams" / f"{v:08d}_cam.txt").extrinsic,
                                   atol=1e-9)
        assert m["views"][f"{v:08d}"]["centre_move"] > 0
        np.testing.assert_allclose(refined.camera(v).K, given.camera(v).K)  # intrinsics held
    # the depth through the refined cams: one pass, two views, small settings
    conf = depth_stage.DepthConf(method="classic-sweep", device="cpu", num_views=4, views=[0, 3])
    depth_stage.run(given, conf)
    depth_stage.run(refined, conf)
    w_given, w_refined = depth_within(given, true, [0, 3]), depth_within(refined, true, [0, 3])
    print(f"depth within 1 %: {w_given:.3f} -> {w_refined:.3f}")
    assert w_refined > w_given + 0.1, (w_given, w_refined)


@pytest.mark.slow  # two imports with refinement: ~45 s under load
def test_refined_poses_are_the_same_at_one_and_two_threads(scenes, tmp_path):
    """The refinement on 2 COLMAP threads writes byte-identical cams to the one on 1 (before: image ids
    in the order the extraction threads finished, RANSAC per thread, adjustment on every thread)."""
    _, bad = scenes
    cams = []
    for threads in (1, 2):
        r = _gomvs("import", bad, "-w", tmp_path / f"t{threads}", "--refine-poses", "--threads", threads)
        assert r.exit_code == 0, r.output
        cams.append({p.name: p.read_bytes() for p in (tmp_path / f"t{threads}" / "cams").iterdir()})
    assert len(cams[0]) == N and cams[0] == cams[1]
    assert Workspace(tmp_path / "t2").manifest("sfm")["refine_poses"]["applied"]


def test_right_poses_stay_exactly_as_given(scenes, tmp_path):
    """Exact cams (as DTU's calibrated ones): the adjustment gains under MIN_GAIN, so the import
    writes the given cams unchanged, and records the moves it declined."""
    true, _ = scenes
    r = _gomvs("import", true, "-w", tmp_path / "ws", "--refine-poses", "--threads", 1)
    assert r.exit_code == 0, r.output
    ws = Workspace(tmp_path / "ws")
    m = ws.manifest("sfm")["refine_poses"]
    assert m["applied"] is False and m["refined_views"] == 0
    assert m["error_after_px"] > (1 - pose_refine.MIN_GAIN) * m["error_given_px"]
    for v in range(N):
        np.testing.assert_array_equal(ws.camera(v).extrinsic,
                                      read_cam(true / "cams" / f"{v:08d}_cam.txt").extrinsic)


def test_too_few_matching_views_is_one_line_and_writes_nothing(scenes, tmp_path):
    import cv2

    _, bad = scenes
    flat = tmp_path / "flat"
    shutil.copytree(bad, flat)
    for p in (flat / "images").iterdir():  # no texture: nothing to match
        cv2.imwrite(str(p), np.full((SIZE[1], SIZE[0], 3), 128, np.uint8))
    r = _gomvs("import", flat, "-w", tmp_path / "ws", "--refine-poses", "--threads", 1)
    assert r.exit_code != 0
    lines = [ln for ln in r.output.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and "--refine-poses" in lines[0] and "views match" in lines[0], r.output
    assert Workspace(tmp_path / "ws").key("sfm") is None


def test_options_and_key(tmp_path):
    assert "refine_poses" not in _key_options(ImportConf())  # the default keeps every workspace's key
    assert _key_options(ImportConf(refine_poses=True))["refine_poses"] is True
    r = _gomvs("import", tmp_path / "none", "-w", tmp_path / "ws", "--refine-intrinsics")
    assert r.exit_code != 0 and "--refine-intrinsics goes with --refine-poses" in r.output, r.output


def test_gauge_recovers_a_similarity_on_a_straight_path():
    """The gauge from orientations + centres is exact on a straight camera path, where the centres
    alone leave the rotation about the path free."""
    rng = np.random.default_rng(3)
    Rs = np.array([rotation(rng.normal(size=3), rng.uniform(0, 90)) for _ in range(6)])
    cs = np.outer(np.linspace(0, 1, 6), [1.0, 0.2, 0.0])  # collinear centres
    s, R, t = 1.7, rotation(np.array([0.3, 1.0, -0.2]), 25.0), np.array([0.5, -2.0, 3.0])
    # world_given = s R world_new + t: a camera's world->camera rotation becomes R_c R^T
    new_R = np.array([Rc @ R for Rc in Rs])
    new_c = (cs - t) @ R / s
    s2, R2, t2 = pose_refine.gauge(new_R, new_c, Rs, cs)
    assert s2 == pytest.approx(s) and np.allclose(R2, R) and np.allclose(t2, t)


def test_reconstruct_refine_poses_needs_cameras(scenes, tmp_path, monkeypatch):
    """`reconstruct --refine-poses` imports a scene's cameras with the refinement on; on photos
    without cameras it is one line, before any stage runs."""
    from pipelines.cameras import import_scene
    from pipelines.errors import GomvsError

    true, bad = scenes
    seen = []

    def stop(ws, conf, force=False):
        seen.append(conf)
        raise GomvsError("stopped after the import's options")

    monkeypatch.setattr(import_scene, "run", stop)
    r = _gomvs("reconstruct", bad, "-w", tmp_path / "ws0", "--refine-poses", "--workers", 1)
    assert r.exit_code != 0 and len(seen) == 1 and seen[0].refine_poses and not seen[0].depth
    r = _gomvs("reconstruct", true / "images", "-w", tmp_path / "ws", "--refine-poses", "--workers", 1)
    assert r.exit_code != 0
    lines = [ln for ln in r.output.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and "--refine-poses" in lines[0] and "has none" in lines[0], r.output
    assert Workspace(tmp_path / "ws").key("sfm") is None
