"""gomvs mesh: the surface against exact ground truth, the stage's cache, bad input.

Two levels. The method (poisson.surface) on points sampled from a synthetic scene's true surface
with 4 mm noise and one region cut away (no view looked there): the mesh must be closer to GT
than the points, must not bridge the cut, and must cover what the points cover. The stage on a
real (tiny) chain: `gomvs reconstruct` then `gomvs mesh`, scored against the scene's GT.
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from click.testing import CliRunner
from helpers import forget_file_records, ws_digest

from gomvs_cli.main import cli
from pipelines.io import read_ply, write_ply
from pipelines.mesh import metrics
from pipelines.mesh.poisson import SurfaceParams, surface
from pipelines.synth import make_scene, sample_surface

TOL = 0.02  # 2 cm, the tolerance (scenes in metres)


@pytest.mark.parametrize("kind,seed,n", [("object", 4, 60_000), ("room", 9, 60_000)])
def test_surface_is_closer_than_points_and_invents_nothing(kind, seed, n):
    """Points on the true surface with 4 mm noise along the normal and a slab of the scene cut away.

    Tolerance: the issue's 2 cm, or the sample spacing (1/sqrt(density)) where the test's sparse sample is
    coarser than that (the claim is about the method, at the density it is given)."""
    from scipy.spatial import cKDTree

    scene = make_scene(kind, seed)
    xyz, nrm, rgb = sample_surface(scene, n, seed=seed)
    rng = np.random.default_rng(seed)
    noisy = xyz + nrm * rng.normal(0, 0.004, (len(xyz), 1))
    lo, hi = scene.bbox
    a, b = lo[0] + 0.45 * (hi[0] - lo[0]), lo[0] + 0.7 * (hi[0] - lo[0])
    keep = (xyz[:, 0] < a) | (xyz[:, 0] > b)  # no view looked at a < x < b; Poisson would close it
    pts, nrm, rgb = noisy[keep], nrm[keep], rgb[keep]
    m = surface(pts, nrm, rgb, SurfaceParams())
    V, T = m["vertices"], m["triangles"]
    assert len(T) > 1000 and m["colors"] is not None and m["colors"].shape == V.shape

    tol = max(TOL, m["stats"]["spacing"])
    gt = sample_surface(scene, 20_000, seed=seed + 1)[0]  # independent GT samples, where points were
    gt = gt[(gt[:, 0] < a - tol) | (gt[:, 0] > b + tol)]
    mesh = metrics.mesh_scores(V, T, scene.vertices, scene.triangles, gt, tol, samples=50_000)
    cloud = metrics.cloud_scores(pts, scene.vertices, scene.triangles, gt, tol)
    # Poisson averages the noise: vertices at most 80 % of the points' median error.
    assert mesh["accuracy_median"] <= 0.8 * cloud["accuracy_median"], (mesh, cloud)
    assert mesh["far_area"] <= 0.02, mesh  # at most 2 % of the area farther than tol from GT
    assert mesh["completeness"] >= cloud["completeness"], (mesh, cloud)  # the surface fills between points
    # Nothing across the cut: mesh area deeper than 2 cells inside the slab is under 1 %.
    s = metrics.sample_triangles(V, T, 50_000)
    c = 2 * m["stats"]["cell"]
    assert ((s[:, 0] > a + c) & (s[:, 0] < b - c)).mean() < 0.01
    # The colours are the points' colours: per vertex, close to the nearest point's (8-bit, mean abs).
    near = cKDTree(pts).query(V[::20])[1]
    assert np.abs(m["colors"][::20].astype(int) - rgb[near].astype(int)).mean() < 40


def test_sparse_patch_keeps_its_surface_without_inventing_any():
    """A slab of the scene sampled 10x sparser (a part fewer views agreed on). There Poisson's octree
    is coarse and its triangles span several cells, so trimming Poisson's vertices at 1.5 cells
    (trim_split=False, the rule before) drops the surface that passes through the sparse points and
    leaves the patch less complete than its points; splitting long edges first (the default) keeps
    it within 1.5 cells of every point, and trim_spacings=1 out to each point's own spacing. What
    either keeps lies on the surface, to within a cell (finer than that nothing is claimed: the
    slab's points are ~3 cells apart)."""
    scene = make_scene("object", 6)
    xyz, nrm, rgb = sample_surface(scene, 60_000, seed=6)
    xyz = xyz + nrm * np.random.default_rng(6).normal(0, 0.002, (len(xyz), 1))
    lo, hi = scene.bbox
    a, b = lo[0] + 0.3 * (hi[0] - lo[0]), lo[0] + 0.6 * (hi[0] - lo[0])
    slab = (xyz[:, 0] > a) & (xyz[:, 0] < b)
    keep = ~slab | (np.arange(len(xyz)) % 10 == 0)
    pts, nrm, rgb = xyz[keep], nrm[keep], rgb[keep]
    gt = sample_surface(scene, 20_000, seed=7)[0]
    gt = gt[(gt[:, 0] > a + 0.05) & (gt[:, 0] < b - 0.05)]  # GT inside the sparse slab
    runs = [surface(pts, nrm, rgb, SurfaceParams(**o))
            for o in ({"trim_split": False}, {}, {"trim_spacings": 1.0})]
    tol = runs[0]["stats"]["cell"]  # one cell: the fixed radius is 1.5 of them
    cloud = metrics.cloud_scores(pts, scene.vertices, scene.triangles, gt, tol)
    old, split, spaced = (metrics.mesh_scores(m["vertices"], m["triangles"], scene.vertices, scene.triangles,
                                              gt, tol, 30_000) for m in runs)
    # Measured: completeness within one cell 0.16 (vertices trimmed as they come) / 0.48 (split) /
    # 0.82 (spaced) / 0.18 (points).
    assert runs[0]["stats"]["split_vertices"] == 0 < runs[1]["stats"]["split_vertices"]
    assert split["completeness"] >= cloud["completeness"] > old["completeness"] + 0.01, (old, split, cloud)
    assert spaced["completeness"] >= split["completeness"], (split, spaced)
    # far area within one cell: 0.8 % (old) / 0.8 % (split) / 1.5 % (spaced); accuracy 1.22 / 1.36 / 1.68 mm
    # vs the points' 1.34 (the kept sparse surface is the coarse octree's, less accurate than its points)
    assert (split["far_area"] <= 0.02
            and split["accuracy_median"] <= 1.1 * cloud["accuracy_median"]), (split, cloud)
    assert (spaced["far_area"] <= 0.02
            and spaced["accuracy_median"] <= 1.4 * cloud["accuracy_median"]), (spaced, cloud)


def test_trim_normals_cuts_surface_the_fused_normals_do_not_face():
    """Exact-surface points (2 mm noise) of an object scene: Poisson still closes narrow gaps and
    rounds into concave corners, surface no point faces (its points' normals point elsewhere). The
    normal-agreement trim (mean |cos| >= 0.5 over the points within 3 cells) removes most of that far
    area and little else. Measured (when pieces under 10 triangles were dropped): far area 1.05 % -> 0.07 %,
    completeness 90.4 -> 88.9 %."""
    scene = make_scene("object", 8)
    xyz, nrm, rgb = sample_surface(scene, 60_000, seed=8)
    xyz = xyz + nrm * np.random.default_rng(8).normal(0, 0.002, (len(xyz), 1))
    gt = sample_surface(scene, 20_000, seed=9)[0]
    plain, cut = (surface(xyz, nrm, rgb, SurfaceParams(trim_normals=t)) for t in (0.0, 0.5))
    p, c = (metrics.mesh_scores(m["vertices"], m["triangles"], scene.vertices, scene.triangles, gt, TOL,
                                50_000)
            for m in (plain, cut))
    assert plain["stats"]["trimmed_askew"] == 0 < cut["stats"]["trimmed_askew"]
    assert p["far_area"] > 0.005 and c["far_area"] <= 0.3 * p["far_area"], (p, c)
    assert c["completeness"] >= p["completeness"] - 0.03, (p, c)


def test_simplify_keeps_to_the_budget():
    scene = make_scene("object", 2)
    xyz, nrm, rgb = sample_surface(scene, 60_000, seed=2)
    m = surface(xyz, nrm, rgb, SurfaceParams(simplify=5000))
    assert 0 < len(m["triangles"]) <= 5000 and m["colors"] is not None


# ------------------------------------------------------------------------------------------ the stage
def test_mesh_on_a_real_chain_against_gt(mesh_chain):
    scene, ws = mesh_chain
    m = read_ply(ws / "mesh.ply")
    cloud = read_ply(ws / "fused.ply")
    gt = read_ply(scene / "gt" / "mesh.ply")
    gt_pts = read_ply(scene / "gt" / "points.ply")["xyz"]
    assert m["xyz"].dtype == np.float64 and "faces" in m and m["rgb"].shape == m["xyz"].shape
    ms = metrics.mesh_scores(m["xyz"], m["faces"], gt["xyz"], gt["faces"], gt_pts, TOL, samples=50_000)
    cs = metrics.cloud_scores(cloud["xyz"], gt["xyz"], gt["faces"], gt_pts, TOL)
    # Stated tolerances for a 6-view 192x160 reconstruction (its cloud is far coarser than 2 cm).
    # Per vertex vs per point only a loose guard: the cloud is densest where its depth is best, so its
    # per-point median moves with what fusion keeps (0.94x before fusion kept two-view surface, 1.24x
    # after, with the mesh better per area both times); the claim is the per-area one below.
    assert ms["accuracy_median"] <= 1.5 * cs["accuracy_median"], (ms, cs)
    # Far area vs the cloud's per-point far share, also a loose guard (unlike with unlike): 7.4 % vs
    # 6.6 % with Poisson's vertices trimmed as they come, 7.9-8.1 % since the trim splits long edges
    # first (the surface through sparse points is kept: completeness 34.9 -> 36.5 %).
    assert ms["far_area"] <= max(0.05, 1.3 * cs["far_points"]), (ms, cs)
    assert ms["completeness"] >= 0.8 * cs["completeness"], (ms, cs)
    # Per unit of area (the cloud's points weighted by the area each stands for): the mesh is no less
    # accurate than its cloud and has no more surface far from GT (measured 4.1 vs 5.3 mm, 3.9 vs 9.3 %;
    # on main at 0ce7352, fusion keeping two-view surface: 4.0 vs 5.3 mm, 4.7 vs 12.2 %).
    assert ms["accuracy_median_area"] <= cs["accuracy_median_area"], (ms, cs)
    assert ms["far_area"] <= cs["far_area"], (ms, cs)
    man = json.loads((ws / "mesh" / "manifest.json").read_text())
    assert man["upstream"] == {"fuse": json.loads((ws / "fuse" / "manifest.json").read_text())["key"]}
    assert man["stats"]["triangles"] == len(m["faces"]) and man["peak_rss_mb"] > 0
    import cv2

    prev = cv2.imread(str(ws / "mesh" / "preview.png"))
    assert prev is not None and prev.std() > 5  # something was drawn


def test_mesh_cache_and_option_change(mesh_chain, tmp_path):
    ws = tmp_path / "ws"
    shutil.copytree(mesh_chain[1], ws)
    mtime = (ws / "mesh" / "manifest.json").stat().st_mtime_ns
    r = CliRunner().invoke(cli, ["mesh", "-w", str(ws)])
    assert r.exit_code == 0 and (ws / "mesh" / "manifest.json").stat().st_mtime_ns == mtime, r.output
    before = {s: (ws / s / "manifest.json").stat().st_mtime_ns for s in ("sfm", "depth", "fuse")}
    r = CliRunner().invoke(cli, ["mesh", "-w", str(ws), "--simplify", "3000"])
    assert r.exit_code == 0, r.output
    assert len(read_ply(ws / "mesh.ply")["faces"]) <= 3000
    assert (ws / "mesh" / "manifest.json").stat().st_mtime_ns != mtime
    assert {s: (ws / s / "manifest.json").stat().st_mtime_ns for s in before} == before
    key = json.loads((ws / "mesh" / "manifest.json").read_text())["key"]
    r = CliRunner().invoke(cli, ["mesh", "-w", str(ws), "--simplify", "3000", "--trim-spacings", "1"])
    man = json.loads((ws / "mesh" / "manifest.json").read_text())
    assert r.exit_code == 0 and man["options"]["trim_spacings"] == 1.0 and man["key"] != key, r.output
    r = CliRunner().invoke(cli, ["mesh", "-w", str(ws), "--simplify", "3000", "--trim-spacings", "1",
                                 "--trim-normals", "0.5"])
    man2 = json.loads((ws / "mesh" / "manifest.json").read_text())
    assert r.exit_code == 0 and man2["options"]["trim_normals"] == 0.5 and man2["key"] != man["key"], r.output
    assert man2["options"]["trim_split"] is True  # the default; the rule before is one flag away
    r = CliRunner().invoke(cli, ["mesh", "-w", str(ws), "--simplify", "3000", "--no-trim-split"])
    man3 = json.loads((ws / "mesh" / "manifest.json").read_text())
    assert (r.exit_code == 0 and man3["options"]["trim_split"] is False
            and man3["key"] not in (key, man2["key"])), r.output
    assert man3["stats"]["split_vertices"] == 0
    # the free-space test reads the workspace's depth maps; off (0) is the rule before it
    assert man3["options"]["vis_free"] == 0 and man3["stats"]["trimmed_seen_through"] == 0
    # ...and with it off, its tolerances are not read: changing one is a cache hit, not a new solve
    r = CliRunner().invoke(cli,
                           ["mesh", "-w", str(ws), "--simplify", "3000", "--no-trim-split", "--vis-rel",
                            "0.02"])
    assert r.exit_code == 0 and "cached" in r.output, r.output
    assert json.loads((ws / "mesh" / "manifest.json").read_text())["key"] == man3["key"]
    r = CliRunner().invoke(cli,
                           ["mesh", "-w", str(ws), "--simplify", "3000", "--no-trim-split", "--vis-free", "1",
                                 "--vis-rel", "0.002"])
    man4 = json.loads((ws / "mesh" / "manifest.json").read_text())
    assert r.exit_code == 0 and man4["options"]["vis_free"] == 1 and man4["key"] != man3["key"], r.output
    assert man4["options"]["vis_rel"] == 0.002 and man4["stats"]["trimmed_seen_through"] > 0


@pytest.mark.parametrize("option", [["--vis-free", "-1"], ["--vis-rel", "0"], ["--vis-conf", "1.5"]])
def test_view_test_options_out_of_range_are_one_line(tmp_path, option):
    line = _one_error_line(CliRunner().invoke(cli, ["mesh", "-w", str(tmp_path / "ws"), *option]))
    assert f"{option[0]} {float(option[1]) if option[0] != '--vis-free' else int(option[1])}" in line


def _one_error_line(r) -> str:
    lines = [ln for ln in r.output.splitlines() if ln.strip()]
    assert r.exit_code != 0 and len(lines) == 1 and lines[0].startswith("error:"), r.output
    return lines[0]


def test_mesh_before_fusion_says_what_to_run(tmp_path):
    line = _one_error_line(CliRunner().invoke(cli, ["mesh", "-w", str(tmp_path / "ws")]))
    assert "gomvs fuse" in line


def test_trim_normals_out_of_range_is_one_line(tmp_path):
    """A mean |cos| above 1 would drop every triangle and then blame --trim-cells: say so up front."""
    line = _one_error_line(CliRunner().invoke(cli,
                                              ["mesh", "-w", str(tmp_path / "ws"), "--trim-normals", "1.5"]))
    assert "--trim-normals 1.5" in line and "between 0" in line


@pytest.mark.parametrize("radius", ["0", "-1"])
def test_trim_radius_not_positive_is_one_line(tmp_path, radius):
    """A radius of 0 trims every vertex; before that the edge split would cut the mesh ~40x finer."""
    line = _one_error_line(CliRunner().invoke(cli,
                                              ["mesh", "-w", str(tmp_path / "ws"), "--trim-cells", radius]))
    assert f"--trim-cells {float(radius)}" in line and "positive" in line


@pytest.mark.parametrize("options, names, not_named", [
    ([], ["--trim-cells"], ["--density-drop", "--vis-free"]),  # the defaults: only the distance trim is on
    (["--density-drop", "2", "--vis-free", "2"],
     ["--trim-cells", "--density-drop (now 2.0)", "--vis-free (now 2)"], [])])
def test_empty_surface_names_only_the_trims_that_are_on(mesh_chain, tmp_path, monkeypatch, options, names,
                                                        not_named):
    """Advice to raise a trim that is off (density_drop 0) would turn it on and cut more."""
    import pipelines.mesh.stage as mesh_stage

    ws = tmp_path / "ws"
    shutil.copytree(mesh_chain[1], ws, ignore=shutil.ignore_patterns("mesh", "mesh.ply"))
    empty = {"vertices": np.zeros((0, 3)), "triangles": np.zeros((0, 3), int), "colors": None,
             "vertex_normals": None, "stats": {}}
    monkeypatch.setattr(mesh_stage, "surface", lambda *a, **k: empty)
    line = _one_error_line(CliRunner().invoke(cli, ["mesh", "-w", str(ws), *options]))
    assert "trimmed surface is empty" in line
    assert all(n in line for n in names) and not any(n in line for n in not_named), line
    assert not (ws / "mesh.ply").exists()


def test_cloud_without_normals_says_what_to_run(mesh_chain, tmp_path):
    _, ws = mesh_chain
    ws2 = tmp_path / "ws"
    shutil.copytree(ws, ws2, ignore=shutil.ignore_patterns("mesh", "mesh.ply"))
    c = read_ply(ws2 / "fused.ply")
    # A workspace from an older gomvs: its fusion wrote no nx ny nz, its manifest no file records.
    write_ply(ws2 / "fused.ply", c["xyz"], c["rgb"])
    forget_file_records(ws2, "fuse")
    before = ws_digest(ws2)
    line = _one_error_line(CliRunner().invoke(cli, ["mesh", "-w", str(ws2)]))
    assert "normals" in line and "gomvs fuse" in line
    assert ws_digest(ws2) == before


def test_threaded_poisson_crash_falls_back_to_one_thread(monkeypatch):
    """The threaded solve runs in a child; when it dies (Open3D's random segfault) the solve is
    redone on one thread in-process, and that surface is a sphere of the right radius."""
    import subprocess

    from pipelines.mesh import solve

    rng = np.random.default_rng(0)
    n = rng.normal(size=(3000, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    died = []

    def segfault(cmd, **kw):
        died.append(cmd)
        return subprocess.CompletedProcess(cmd, -11, "", "Segmentation fault")

    warned = []
    monkeypatch.setattr(solve.subprocess, "run", segfault)
    monkeypatch.setattr(solve.log, "warn", warned.append)
    v, t, c, dens = solve.poisson(n * 2.0, n, None, depth=6, threads=2)
    assert died and c is None and len(t) > 500 and len(dens) == len(v)
    r = np.linalg.norm(v, axis=1)
    assert abs(np.median(r) - 2.0) < 0.05, np.median(r)
    assert len(warned) == 1 and "threaded Poisson died (signal 11" in warned[0]
    monkeypatch.undo()
    v2, t2, _, _ = solve.poisson(n * 2.0, n, None, depth=6, threads=2)  # the real child process
    assert len(t2) > 500 and abs(np.median(np.linalg.norm(v2, axis=1)) - 2.0) < 0.05
