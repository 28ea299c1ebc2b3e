"""`gomvs import` of depth maps made elsewhere (release test output, COLMAP dense workspace), then
`gomvs fuse` on them, checked against the synthetic scene's GT mesh."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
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
from helpers import ws_digest

from gomvs_cli.main import cli
from pipelines.colmap_array import read_colmap_array, write_colmap_array
from pipelines.io import read_cam, read_pfm, read_ply, write_pfm
from pipelines.workspace import Workspace


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    from pipelines.synth import render_scene

    return render_scene(tmp_path_factory.mktemp("synth") / "scene", kind="object", views=6, size=(160, 120), seed=7,
                        points=20_000)


def gomvs(*args):
    return CliRunner().invoke(cli, ["-q", *map(str, args)])


def one_error_line(result) -> str:
    assert result.exit_code != 0, result.output
    lines = [ln for ln in result.output.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), result.output
    return lines[0]


# ----------------------------------------------------------------------------------------- release layout
def test_release_layout_at_half_resolution_fuses_to_gt(scene, tmp_path):
    src = release_output(scene, tmp_path / "scan", step=2)
    before = ws_digest(src)
    ws = Workspace(tmp_path / "ws")
    r = gomvs("import", src, "-w", ws.root)
    assert r.exit_code == 0, r.output
    m = ws.manifest("depth")
    assert m["options"]["source"] == "import" and m["options"]["layout"] == "mvsnet"
    assert m["upstream"]["sfm"] == ws.key("sfm") and m["views"] == list(range(6))
    assert m["depth_size"] == [80, 60] and m["source"]["stage_confidences"] == 6
    for v in range(6):
        assert np.array_equal(read_pfm(ws.path("depth", f"{v:08d}.pfm")), read_pfm(src / "depth_est" / f"{v:08d}.pfm"))
        assert ws.path("confidence", f"{v:08d}_3.pfm").exists()
        # '0 0 0 0' on line 11: the range comes from the depth map and holds the GT depth.
        gt = read_pfm(scene / "gt" / "depth" / f"{v:08d}.pfm")
        lo, hi = ws.camera(v).depth_range()
        assert np.mean((gt[gt > 0] > lo) & (gt[gt > 0] < hi)) > 0.99
        np.testing.assert_allclose(ws.camera(v).K, read_cam(scene / "cams" / f"{v:08d}_cam.txt").K)
    r = gomvs("fuse", "-w", ws.root, "--dynamic")
    assert r.exit_code == 0, r.output
    xyz = read_ply(ws.fused_path)["xyz"]
    dist = mesh_distance(scene, xyz)
    noise = SIGMA * scale_of(scene)
    # Measured 0.17 / 0.49 x noise (the same as at full resolution): the K scaled to the half-size
    # maps adds no bias; a quarter-pixel slip there would cost ~1.2 x noise.
    assert np.median(dist) < 0.3 * noise and np.percentile(dist, 90) < noise, (np.median(dist), noise)
    assert np.mean(dist > 5 * noise) < 0.005  # the low-confidence outliers are gone
    assert completeness(scene, xyz, 4 * noise + footprint(scene, 2)) > 0.55  # measured 0.63
    assert ws_digest(src) == before  # the input is never touched


def test_every_preset_runs_and_cache_chain(scene, tmp_path):
    src = release_output(scene, tmp_path / "scan", seed=1)
    ws = Workspace(tmp_path / "ws")
    assert gomvs("import", src, "-w", ws.root).exit_code == 0
    noise = SIGMA * scale_of(scene)
    for preset in ("default", "dtu", "tnt", "eth3d"):
        # dtu's 3-D distance is in scene units (DTU mm): give it the noise scale here.
        extra = ["--dist-3d", 3 * noise] if preset == "dtu" else []
        r = gomvs("fuse", "-w", ws.root, "--preset", preset, *extra)
        assert r.exit_code == 0, (preset, r.output)
        xyz = read_ply(ws.fused_path)["xyz"]
        dist = mesh_distance(scene, xyz)  # measured median 0.17-0.20 x noise, completeness 0.71-0.82
        assert np.median(dist) < 0.3 * noise and np.mean(dist > 5 * noise) < 0.005, preset
        assert completeness(scene, xyz, 4 * noise + footprint(scene, 1)) > 0.65, preset
    # Same files again: both stages cached, the cloud untouched.
    t = ws.fused_path.stat().st_mtime_ns
    key = ws.key("depth")
    assert gomvs("import", src, "-w", ws.root).exit_code == 0 and ws.key("depth") == key
    assert gomvs("fuse", "-w", ws.root, "--preset", "eth3d").exit_code == 0 and ws.fused_path.stat().st_mtime_ns == t
    # One depth map changed: a new depth key, and fusion reruns on it.
    d = read_pfm(src / "depth_est" / "00000002.pfm")
    write_pfm(src / "depth_est" / "00000002.pfm", d * 1.01)
    assert gomvs("import", src, "-w", ws.root).exit_code == 0
    assert ws.key("depth") != key
    np.testing.assert_array_equal(read_pfm(ws.path("depth", "00000002.pfm")), (d * 1.01).astype(np.float32))
    assert gomvs("fuse", "-w", ws.root, "--preset", "eth3d").exit_code == 0 and ws.fused_path.stat().st_mtime_ns != t


# ----------------------------------------------------------------------------------------- COLMAP
def test_colmap_array_round_trip_and_pycolmap_agree(tmp_path):
    import pycolmap

    rng = np.random.default_rng(3)
    d = rng.uniform(0.5, 9.0, (7, 11)).astype(np.float32)
    d[2, 3] = 0.0
    write_colmap_array(tmp_path / "a.geometric.bin", d)
    assert (tmp_path / "a.geometric.bin").read_bytes().startswith(b"11&7&1&")
    np.testing.assert_array_equal(read_colmap_array(tmp_path / "a.geometric.bin"), d)
    # pycolmap (COLMAP's own Mat<float> reader/writer) reads ours and we read its.
    m = pycolmap.DepthMap()
    m.read(str(tmp_path / "a.geometric.bin"))
    np.testing.assert_array_equal(m.to_array(), d)
    pycolmap.DepthMap.from_array(d.T.copy(), 0.5, 9.0).write(str(tmp_path / "b.bin"))
    np.testing.assert_array_equal(read_colmap_array(tmp_path / "b.bin"), d.T)
    n = rng.normal(size=(5, 4, 3)).astype(np.float32)
    write_colmap_array(tmp_path / "n.bin", n)
    np.testing.assert_array_equal(read_colmap_array(tmp_path / "n.bin"), n)
    (tmp_path / "t.bin").write_bytes((tmp_path / "a.geometric.bin").read_bytes()[:-8])
    with pytest.raises(Exception, match="truncated"):
        read_colmap_array(tmp_path / "t.bin")


def test_colmap_dense_workspace_fuses_to_gt(scene, tmp_path):
    src = colmap_dense(scene, tmp_path / "dense")
    ws = Workspace(tmp_path / "ws")
    r = gomvs("import", src, "-w", ws.root)
    assert r.exit_code == 0, r.output
    m = ws.manifest("depth")
    assert m["source"]["layout"] == "colmap" and m["source"]["kind"] == "geometric" and m["views"] == list(range(6))
    np.testing.assert_array_equal(read_pfm(ws.path("depth", "00000004.pfm")),
                                  read_colmap_array(src / "stereo" / "depth_maps" / "view_004.png.geometric.bin"))
    r = gomvs("fuse", "-w", ws.root, "--dynamic")
    assert r.exit_code == 0, r.output
    xyz = read_ply(ws.fused_path)["xyz"]
    noise = SIGMA * scale_of(scene)
    # COLMAP's pixel-centre convention and ours agree at full resolution: no half-pixel bias.
    dist = mesh_distance(scene, xyz)
    assert np.median(dist) < 0.3 * noise and np.mean(dist > 5 * noise) < 0.005, (np.median(dist), noise)
    assert completeness(scene, xyz, 4 * noise + footprint(scene, 1)) > 0.65


# ----------------------------------------------------------------------------------------- bad input
@pytest.mark.parametrize("breakage,needle", [
    ("missing", "no depth map for 1 of 6 views (3)"),
    ("nan", "NaN"),
    ("negative", "negative depth"),
    ("transposed", "fits no scaling"),
    ("conf_size", "confidence is"),
])
def test_bad_depth_maps_one_line_and_workspace_kept(scene, tmp_path, breakage, needle):
    src = release_output(scene, tmp_path / "scan", seed=2)
    p = src / "depth_est" / "00000003.pfm"
    d = read_pfm(p)
    if breakage == "missing":
        p.unlink()
    elif breakage == "nan":
        d[5, 5] = np.nan
        write_pfm(p, d)
    elif breakage == "negative":
        d[5:7, 5] = -1.0
        write_pfm(p, d)
    elif breakage == "transposed":
        write_pfm(p, d.T.copy())
    else:
        write_pfm(src / "confidence" / "00000003.pfm", np.ones((10, 10), np.float32))
    ws = tmp_path / "ws"
    shutil.copytree(scene, tmp_path / "plain", ignore=shutil.ignore_patterns("gt"))
    assert gomvs("import", tmp_path / "plain", "-w", ws).exit_code == 0  # an earlier result to keep
    before = ws_digest(ws)
    line = one_error_line(gomvs("import", src, "-w", ws))
    assert needle in line and ("00000003" in line or breakage == "missing"), line
    assert ws_digest(ws) == before
    if breakage == "missing":
        r = gomvs("import", src, "-w", ws, "--allow-missing")
        assert r.exit_code == 0, r.output
        m = Workspace(ws).manifest("depth")
        assert m["skipped_views"] == [3] and m["views"] == [0, 1, 2, 4, 5]
        r = gomvs("fuse", "-w", ws, "--dynamic", "--min-views", 3)
        assert r.exit_code == 0, r.output
        stats = Workspace(ws).manifest("fuse")["stats"]
        assert stats["views"] == 5 and stats["points"] > 1000


def test_colmap_maps_without_model(scene, tmp_path):
    src = colmap_dense(scene, tmp_path / "dense")
    shutil.rmtree(src / "sparse")
    line = one_error_line(gomvs("import", src, "-w", tmp_path / "ws"))
    assert "depth_maps" in line and "without their model" in line
    assert not (tmp_path / "ws" / "depth").exists()
