"""Synthetic scenes: the GT they write must be exact and self-consistent (tiny sizes, fast)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

from pipelines import io
from pipelines.errors import GomvsError
from pipelines.geometry import backproject, project
from pipelines.synth import (
    KINDS,
    gt_pairs,
    make_scene,
    render_sample,
    render_scene,
    render_views,
    sample_cameras,
)

SIZE = (96, 72)


@pytest.fixture(scope="module", params=KINDS)
def rendered(request):
    scene = make_scene(request.param, seed=3)
    cams = sample_cameras(scene, 4, SIZE, seed=3)
    return scene, cams, render_views(scene, cams, SIZE)


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth") / "scene"
    render_scene(out, kind="object", views=4, size=SIZE, seed=5, points=5000)
    return out


def _mesh_distance(vertices, triangles, pts):
    import open3d as o3d

    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(o3d.core.Tensor(np.asarray(vertices, np.float32)), o3d.core.Tensor(np.asarray(triangles, np.uint32)))
    return rc.compute_distance(o3d.core.Tensor(pts.astype(np.float32))).numpy()


def test_depth_backprojects_onto_mesh(rendered):
    scene, cams, out = rendered
    assert out["images"].shape == (4, SIZE[1], SIZE[0], 3) and out["images"].dtype == np.uint8
    assert out["normals"].shape == (4, 3, SIZE[1], SIZE[0])
    for v, cam in enumerate(cams):
        d = out["depth"][v]
        assert (d > 0).mean() > 0.5, "the view should mostly see the scene"
        pts = backproject(d, cam.K, cam.extrinsic)[d > 0]
        dist = _mesh_distance(scene.vertices, scene.triangles, pts)
        # integer-pixel convention: without the +0.5 shift the error would be half a pixel (~1e-2 here)
        assert np.max(dist) < 1e-4 * scene.extent


def test_written_depth_and_mesh_agree(written):
    mesh = io.read_ply(written / "gt/mesh.ply")
    meta = json.loads((written / "gt/scene.json").read_text())
    assert meta["kind"] == "object" and meta["views"] == 4 and meta["size"] == list(SIZE)
    assert 6 < meta["extent"] < 16  # an object on a ~7-unit table
    for v in range(4):
        cam = io.read_cam(written / "cams" / f"{io.view_name(v)}_cam.txt")
        d = io.read_pfm(written / "gt/depth" / f"{io.view_name(v)}.pfm")
        assert d.shape == (SIZE[1], SIZE[0])
        pts = backproject(d, cam.K, cam.extrinsic)[d > 0]
        assert np.max(_mesh_distance(mesh["xyz"], mesh["faces"], pts)) < 1e-4 * meta["extent"]
        # the depth line brackets the GT depth of the view
        assert cam.depth_min < d[d > 0].min() and cam.depth_max > d.max() and cam.depth_num == 192
    pts = io.read_ply(written / "gt/points.ply")
    assert len(pts["xyz"]) == 5000 and (pts["n_views"] >= 1).all()
    # point colours are the scene's texture function (albedo) at the point, in sRGB
    albedo = make_scene("object", seed=5).texture(pts["xyz"][:500])
    assert np.abs(albedo ** (1 / 2.2) * 255 - pts["rgb"][:500].astype(float)).max() <= 1.01
    assert np.max(_mesh_distance(mesh["xyz"], mesh["faces"], pts["xyz"])) < 1e-5 * meta["extent"]
    # every GT point is on the seen surface: in some view, GT depth within a pixel of its projection
    # agrees with its depth (3 % slack: at 96x72 a pixel spans a lot of a grazing table)
    seen = np.zeros(len(pts["xyz"]), int)
    for v in range(4):
        cam = io.read_cam(written / "cams" / f"{io.view_name(v)}_cam.txt")
        d = io.read_pfm(written / "gt/depth" / f"{io.view_name(v)}.pfm")
        uv, z = project(pts["xyz"], cam.K, cam.extrinsic)
        u, r = np.round(uv).astype(int).T
        hit = np.zeros(len(z), bool)
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                uu, rr = u + dx, r + dy
                ok = (uu >= 0) & (uu < SIZE[0]) & (rr >= 0) & (rr < SIZE[1]) & (z > 0)
                hit[ok] |= np.abs(d[rr[ok], uu[ok]] - z[ok]) < 0.03 * z[ok]
        seen += hit
    assert (seen >= 1).mean() > 0.98 and np.corrcoef(seen, pts["n_views"])[0, 1] > 0.8


def _fd_normals(depth, K):
    """Camera-frame normals from central differences of back-projected depth, [3,H,W]."""
    P = backproject(depth, K, np.eye(4)).transpose(2, 0, 1)
    dx = np.zeros_like(P)
    dy = np.zeros_like(P)
    dx[:, :, 1:-1] = P[:, :, 2:] - P[:, :, :-2]
    dy[:, 1:-1] = P[:, 2:] - P[:, :-2]
    n = np.cross(dx, dy, axis=0)
    return n / np.maximum(np.linalg.norm(n, axis=0, keepdims=True), 1e-12)


def test_normals_match_depth_on_planar_pixels(rendered):
    scene, cams, out = rendered
    angles = []
    for v, cam in enumerate(cams):
        planar = out["planar"][v]
        n_gt = out["normals"][v]
        fd = _fd_normals(out["depth"][v], cam.K)
        assert np.allclose(np.linalg.norm(n_gt[:, planar], axis=0), 1, atol=1e-5)
        rays = io.pixel_rays(cam.K, *planar.shape)
        assert ((n_gt * rays).sum(0)[planar] < 0).all(), "GT normals must face the camera"
        cos = np.abs((fd * n_gt).sum(0))[planar]
        angles.append(np.degrees(np.arccos(np.clip(cos, -1, 1))))
    angles = np.concatenate(angles)
    assert len(angles) > 1000
    assert np.percentile(angles, 99) < 1.0


def test_views_are_consistent(rendered):
    """Forward-backward reprojection between views 0 and 1, and view-independent colour."""
    scene, cams, out = rendered
    d0, d1 = out["depth"][0], out["depth"][1]
    h, w = d0.shape
    X = backproject(d0, cams[0].K, cams[0].extrinsic)
    ys, xs = np.nonzero(d0 > 0)
    uv, z = project(X[ys, xs], cams[1].K, cams[1].extrinsic)
    u, v = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h) & (z > 0)
    u, v, z, ys, xs = u[inside], v[inside], z[inside], ys[inside], xs[inside]
    seen = np.abs(d1[v, u] - z) < 0.01 * z  # not occluded in view 1
    assert seen.sum() > 200
    Y = backproject(d1, cams[1].K, cams[1].extrinsic)[v[seen], u[seen]]
    uv0, _ = project(Y, cams[0].K, cams[0].extrinsic)
    err = np.linalg.norm(uv0 - np.stack([xs[seen], ys[seen]], 1), axis=1)
    assert np.median(err) < 0.5 and np.mean(err < 1.5) > 0.9
    # Lambert shading and a 3-D texture: a surface point has (nearly) the same colour in both views
    c0 = out["images"][0][ys[seen], xs[seen]].astype(float)
    c1 = out["images"][1][v[seen], u[seen]].astype(float)
    same = np.median(np.abs(c0 - c1).mean(1))
    shuffled = np.median(np.abs(c0 - np.random.default_rng(0).permutation(c1)).mean(1))
    assert same < 0.5 * shuffled


def test_pairs_are_overlapping_sources(rendered):
    scene, cams, out = rendered
    pairs = gt_pairs(cams, out["depth"])
    assert sorted(pairs) == list(range(len(cams)))
    for ref, srcs in pairs.items():
        assert srcs and all(s != ref for s, _ in srcs)
        scores = [sc for _, sc in srcs]
        assert scores == sorted(scores, reverse=True) and scores[0] > 0
        # the best source sees a good part of the reference's surface
        best = srcs[0][0]
        d = out["depth"][ref]
        uv, z = project(backproject(d, cams[ref].K, cams[ref].extrinsic)[d > 0], cams[best].K, cams[best].extrinsic)
        h, w = d.shape
        inside = (z > 0) & (uv[:, 0] > -0.5) & (uv[:, 0] < w - 0.5) & (uv[:, 1] > -0.5) & (uv[:, 1] < h - 0.5)
        assert inside.mean() > 0.3


def test_written_pairs_and_cams_roundtrip(written):
    pairs = io.read_pair(written / "pair.txt")
    assert sorted(pairs) == [0, 1, 2, 3] and all(len(s) >= 1 for s in pairs.values())
    scene = make_scene("object", seed=5)
    cams = sample_cameras(scene, 4, SIZE, seed=5)
    for v, cam in enumerate(cams):
        back = io.read_cam(written / "cams" / f"{io.view_name(v)}_cam.txt")
        assert np.allclose(back.extrinsic, cam.extrinsic, atol=1e-8) and np.allclose(back.K, cam.K, atol=1e-8)
    img = io.read_image(written / "images/00000000.png")
    assert img.shape == (SIZE[1], SIZE[0], 3)
    n = io.read_normal(written / "gt/normals/00000000.npy")
    d = io.read_pfm(written / "gt/depth/00000000.pfm")
    assert ((np.linalg.norm(n, axis=0) > 0.99) == (d > 0)).all()


@pytest.mark.parametrize("kind", KINDS)
def test_seeds_change_the_scene(kind):
    a, b, a2 = make_scene(kind, seed=0), make_scene(kind, seed=1), make_scene(kind, seed=0)
    assert np.array_equal(a.vertices, a2.vertices) and np.allclose(a.light_dir, a2.light_dir)
    assert a.vertices.shape != b.vertices.shape or not np.allclose(a.vertices, b.vertices)
    assert not np.allclose(a.light_dir, b.light_dir)
    ca, cb = sample_cameras(a, 3, SIZE, 0), sample_cameras(a, 3, SIZE, 1)
    assert not np.allclose(ca[0].extrinsic, cb[0].extrinsic)


@pytest.mark.parametrize("kind", KINDS)
def test_textureless_region_is_flat_colour(kind):
    scene = make_scene(kind, seed=2, textureless=True)
    plain = make_scene(kind, seed=2)
    if kind == "street":  # the untextured facade also loses its window relief, nothing else changes
        assert {tuple(v) for v in scene.vertices} <= {tuple(v) for v in plain.vertices}
    else:
        assert np.array_equal(scene.vertices, plain.vertices), "textureless changes materials only"
    cams = sample_cameras(scene, 3, (128, 96), seed=2)
    out = render_views(scene, cams, (128, 96))
    mask, part = out["textureless"], out["part"]
    assert mask.sum() > 300, "the untextured surface should be visible"
    stds, textured = [], []
    for v in range(len(cams)):
        # one flat face of the untextured part has one colour (no texture, no cast shadows)
        for pid in np.unique(part[v][mask[v] & out["planar"][v]]):
            sel = mask[v] & out["planar"][v] & (part[v] == pid)
            normals = out["normals"][v][:, sel]
            for face in np.unique(np.round(normals, 3), axis=1).T:
                on = sel.copy()
                on[sel] = np.all(np.abs(normals - face[:, None]) < 2e-3, axis=0)
                if on.sum() > 30:
                    stds.append(out["images"][v][on].astype(float).std(0).max())
        tex = out["planar"][v] & ~mask[v]
        if tex.sum() > 30:
            textured.append(out["images"][v][tex].astype(float).std(0).max())
    assert stds and max(stds) < 1.5
    assert np.median(textured) > 10


def test_render_scene_replaces_only_synth_folders(tmp_path):
    other = tmp_path / "other"
    other.mkdir()
    (other / "keep.txt").write_text("x")
    with pytest.raises(GomvsError):
        render_scene(other, views=2, size=(32, 24), points=100)
    out = tmp_path / "s"
    render_scene(out, kind="street", views=2, size=(32, 24), seed=1, points=100)
    render_scene(out, kind="room", views=3, size=(32, 24), seed=1, points=100)
    assert json.loads((out / "gt/scene.json").read_text())["kind"] == "room"
    assert len(list((out / "images").iterdir())) == 3
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")], "no temp folders left behind"


def test_cli(tmp_path):
    from gomvs_cli.main import cli

    runner = CliRunner()
    out = tmp_path / "scene"
    ok = runner.invoke(cli, ["synth", str(out), "--kind", "room", "--views", "3", "--size", "40", "30",
                             "--seed", "4", "--textureless", "--points", "200"])
    assert ok.exit_code == 0, ok.output
    meta = json.loads((out / "gt/scene.json").read_text())
    assert meta["textureless"] and meta["seed"] == 4 and len(list((out / "gt/textureless").iterdir())) == 3
    for args in (["--views", "1"], ["--size", "8", "8"], ["--kind", "cave"], ["--points", "0"]):
        bad = runner.invoke(cli, ["synth", str(tmp_path / "bad"), *args])
        assert bad.exit_code != 0
        lines = [ln for ln in bad.stderr.splitlines() if ln.strip()]
        assert len(lines) == 1 and lines[0].startswith("error:"), bad.stderr
        assert not (tmp_path / "bad").exists()


def test_render_sample_in_memory():
    a = render_sample(seed=11, views=3, size=(48, 32), pairs=True)
    b = render_sample(seed=11, views=3, size=(48, 32))
    assert a["kind"] in KINDS and np.array_equal(a["images"], b["images"])
    for cam, d in zip(a["cams"], a["depth"]):
        assert cam.depth_min < d[d > 0].min() and cam.depth_max > d.max()
    assert sorted(a["pairs"]) == [0, 1, 2]
    kinds = {render_sample(seed=s, views=2, size=(16, 16))["kind"] for s in range(12)}
    assert kinds == set(KINDS), "the seed alone should reach every kind"
