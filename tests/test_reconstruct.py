"""The whole chain through `gomvs reconstruct` on a tiny synthetic scene with ground truth."""

import json

import numpy as np
import pytest
from click.testing import CliRunner

from gomvs_cli.main import cli
from pipelines.io import read_ply


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    from pipelines.synth import render_scene

    return render_scene(tmp_path_factory.mktemp("synth") / "obj", kind="object", views=6, size=(192, 160), seed=11,
                        points=20_000)


def _mtimes(ws):
    return {s: (ws / s / "manifest.json").stat().st_mtime_ns for s in ("sfm", "normals", "depth", "fuse")}


def test_reconstruct_chain_cache_and_accuracy(scene, tmp_path):
    import open3d as o3d

    ws = tmp_path / "ws"
    r = CliRunner().invoke(cli, ["reconstruct", str(scene), "-w", str(ws), "--max-size", "192x160"])
    assert r.exit_code == 0, r.output
    cloud = read_ply(ws / "fused.ply")
    assert len(cloud["xyz"]) > 1000 and cloud["rgb"].shape == cloud["xyz"].shape

    # The cloud lands on the GT surface: median distance below 1 % of the scene extent.
    gt = read_ply(scene / "gt" / "mesh.ply")
    mesh = o3d.t.geometry.TriangleMesh()
    mesh.vertex.positions = o3d.core.Tensor(gt["xyz"].astype(np.float32))
    mesh.triangle.indices = o3d.core.Tensor(gt["faces"].astype(np.int32))
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(mesh)
    dist = rc.compute_distance(o3d.core.Tensor(cloud["xyz"].astype(np.float32))).numpy()
    extent = json.loads((scene / "gt" / "scene.json").read_text())["extent"]
    assert np.median(dist) < 0.01 * extent, (np.median(dist), extent)

    # A rerun is a cache hit for every stage; a changed fusion option reruns fusion only.
    before = _mtimes(ws)
    r = CliRunner().invoke(cli, ["reconstruct", str(scene), "-w", str(ws), "--max-size", "192x160"])
    assert r.exit_code == 0, r.output
    assert _mtimes(ws) == before
    r = CliRunner().invoke(cli, ["reconstruct", str(scene), "-w", str(ws), "--max-size", "192x160",
                                 "--fuse-preset", "eth3d"])
    assert r.exit_code == 0, r.output
    after = _mtimes(ws)
    assert [s for s in before if before[s] != after[s]] == ["fuse"]


def test_reconstruct_bad_input_is_one_line(tmp_path):
    r = CliRunner().invoke(cli, ["reconstruct", str(tmp_path / "missing"), "-w", str(tmp_path / "ws")])
    assert r.exit_code != 0
    lines = [ln for ln in r.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:") and "missing" in lines[0]
