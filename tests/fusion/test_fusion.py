"""gomvs fuse: filters against ground truth on an analytic scene, the release's algorithm, bad input.

The scene (bounded ground plane + two spheres, ray-cast exactly; benchmarks/bench_fusion.py) has
exact GT depth; the inputs are GT depth with 1 % relative noise and 5 % outliers (moved 10-40 %
along the ray, with the same confidences as inliers so only geometry can find them).
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import forget_file_records

from pipelines import fusion, log
from pipelines.errors import GomvsError
from pipelines.fusion import filters as ff
from pipelines.fusion.options import FOR_TRAINING_FREE
from pipelines.io import read_pfm, read_ply, view_name, write_cam, write_pfm
from pipelines.workspace import Workspace

_spec = importlib.util.spec_from_file_location("bench_fusion", Path(__file__).parents[2] / "benchmarks" / "bench_fusion.py")
bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench)

SIZE = (96, 72)
NOISE = 0.01


@pytest.fixture(scope="module")
def scene():
    return bench.make_scene(8, SIZE, n_src=4, seed=3, noise=NOISE, outliers=0.05)


def _sigma(sc) -> float:
    """The noise level in scene units: 1 % of the median GT depth."""
    return NOISE * float(np.median(np.concatenate([g[g > 0] for g in sc["gt"]])))


def _outliers_kept(sc, out) -> float:
    kept = sum(int(sc["outliers"][v].reshape(-1)[out["pixel"][out["view"] == v]].sum()) for v in np.unique(out["view"]))
    return kept / sum(int(o.sum()) for o in sc["outliers"])


# Thresholds matched to 1 % noise (the presets are for network depth, whose errors are smaller):
# about 3 sigma of the difference of two noisy depths.
NOISE_CONFS = {
    "standard": dict(method="standard", reproj_px=2.0, rel_depth=0.04, min_views=2),
    "dynamic": dict(method="dynamic", dyn_depth_base=0.004, min_views=3),
    "o3d": dict(method="o3d", min_views=3),
}


@pytest.mark.parametrize("method", ["standard", "dynamic", "o3d"])
def test_accuracy_completeness_outliers(scene, method):
    sigma = _sigma(scene)
    extra = dict(dist_3d=3 * sigma) if method == "o3d" else {}
    conf = fusion.make_conf("default", **NOISE_CONFS[method], **extra)
    out = fusion.fuse_arrays(scene["depths"], scene["confs"], scene["cams"], scene["images"], scene["pairs"], conf)
    s = bench.score(out["xyz"], bench.gt_points(scene, step=2, every=1), sigma)
    assert s["accuracy"] < 1.5 * sigma, s
    assert s["completeness"] >= 0.90, s
    assert _outliers_kept(scene, out) <= 0.01
    # every point carries a colour from its image, a unit normal and >= min_views + 1 views
    assert out["rgb"].dtype == np.uint8 and out["rgb"].std() > 10
    np.testing.assert_allclose(np.linalg.norm(out["normals"], axis=1), 1.0, atol=1e-3)
    assert out["count"].min() >= conf.min_views


def test_normals_match_the_analytic_surface(scene):
    conf = fusion.make_conf("default", **NOISE_CONFS["standard"])
    gt = [g for g in scene["gt"]]  # clean depth: normals from depth should be near exact
    out = fusion.fuse_arrays(gt, None, scene["cams"], scene["images"], scene["pairs"], conf)
    p = out["xyz"].astype(np.float64)
    true_n = np.tile([0.0, 0.0, 1.0], (len(p), 1))
    for c, r in bench.SPHERES:
        on = np.abs(np.linalg.norm(p - c, axis=1) - r) < np.abs(p[:, 2])
        true_n[on] = (p[on] - c) / r
    ang = np.degrees(np.arccos(np.clip(np.abs((out["normals"] * true_n).sum(1)), 0, 1)))
    assert np.median(ang) < 3.0
    # given normal maps win over depth-derived ones: a constant camera-frame normal comes out rotated
    given = [np.broadcast_to(np.array([0, 0, -1.0], np.float32)[:, None, None], (3, *g.shape)).copy() for g in gt]
    out2 = fusion.fuse_arrays(gt, None, scene["cams"], scene["images"], scene["pairs"], conf, normals=given)
    v = out2["view"][0]
    np.testing.assert_allclose(out2["normals"][0], scene["cams"][v].R.T @ [0, 0, -1.0], atol=1e-5)


def test_dynamic_levels_equal_the_release_masks():
    """One level index + histogram == the release's nine nested masks and its keep rule."""
    g = torch.Generator().manual_seed(0)
    S, N = 6, 4000
    e_p = torch.rand(S, N, generator=g) * 3.5
    e_d = torch.rand(S, N, generator=g) * 0.01
    e_p[0, :50] = float("inf")
    hist = torch.zeros(11, N)
    for s in range(S):
        k = ff.level_index(e_p[s] ** 2, e_d[s] ** 2, 0.25, 1 / 1300, 10)
        hist.scatter_add_(0, k[None], torch.ones(1, N))
    keep, count10 = ff.dynamic_keep(hist, 5)
    ep, ed = e_p.numpy(), e_d.numpy()
    masks = [(ep < i / 4) & (ed < i / 1300) for i in range(2, 11)]
    sums = [m.sum(0) for m in masks]
    ref = sums[-1] >= 5
    for i in range(2, S + 1):
        ref |= sums[i - 2] >= i
    np.testing.assert_array_equal(count10.numpy(), sums[-1])
    np.testing.assert_array_equal(keep.numpy(), ref)
    assert 0.05 < ref.mean() < 0.95  # the test data exercises both outcomes


def test_two_view_rule_adds_level_one_with_one_source():
    """dynamic_keep(one_source=all) == the release's rule OR (one source with e_p < 1/4 and e_d < 1/1300)."""
    g = torch.Generator().manual_seed(1)
    S, N = 3, 4000
    e_p, e_d = torch.rand(S, N, generator=g) * 1.5, torch.rand(S, N, generator=g) * 0.003
    hist = torch.zeros(11, N)
    for s in range(S):
        hist.scatter_add_(0, ff.level_index(e_p[s] ** 2, e_d[s] ** 2, 0.25, 1 / 1300, 10)[None], torch.ones(1, N))
    release, _ = ff.dynamic_keep(hist, 5)
    keep, _ = ff.dynamic_keep(hist, 5, one_source=torch.ones(N, dtype=torch.bool))
    level1 = ((e_p < 0.25) & (e_d < 1 / 1300)).any(0)
    np.testing.assert_array_equal(keep.numpy(), (release | level1).numpy())
    assert (keep & ~release).sum() > 50  # the data has pixels only the new level keeps
    # one_level l (FuseConf.dyn_two_view_level): one source within l / 4 px and l / 1300
    keep4, _ = ff.dynamic_keep(hist, 5, one_source=torch.ones(N, dtype=torch.bool), one_level=4)
    level4 = ((e_p < 1.0) & (e_d < 4 / 1300)).any(0)
    np.testing.assert_array_equal(keep4.numpy(), (release | level4).numpy())
    assert (keep4 & ~keep).sum() > 50


def test_two_view_level_keeps_a_noisy_surface_two_views_see():
    """Each view with one source, depth noise 0.2 % (a few tenths of a pixel): one source within a
    quarter pixel keeps under half of the inliers, within one pixel (dyn_two_view_level 4) most of
    them, at the same accuracy and with almost none of the outliers (10-40 % off)."""
    sc = bench.make_scene(6, SIZE, n_src=1, seed=4, noise=2e-3, outliers=0.05)
    sigma = 2e-3 * float(np.median(np.concatenate([g[g > 0] for g in sc["gt"]])))
    inliers = sum(int(((g > 0) & ~o).sum()) for g, o in zip(sc["gt"], sc["outliers"]))
    kept = {}
    for level in (1, 4):
        conf = fusion.make_conf("default", conf_thresh=0.0, **FOR_TRAINING_FREE, dyn_two_view_level=level)
        out = fusion.fuse_arrays(sc["depths"], sc["confs"], sc["cams"], sc["images"], sc["pairs"], conf)
        kept[level] = len(out["xyz"]) / inliers
        assert _outliers_kept(sc, out) < 0.005
        assert bench.surface_distance(out["xyz"].astype(np.float64)).mean() < 0.5 * sigma
    assert kept[1] < 0.5 and kept[4] > 0.65, kept  # measured 0.43 -> 0.70
    # the field at its old value stays out of the fuse key (cached clouds keep their keys)
    assert "dyn_two_view_level" not in fusion.FuseConf().options()
    assert fusion.FuseConf(dyn_two_view_level=4).options()["dyn_two_view_level"] == 4
    for bad in (0, 11):  # off without saying so / counting sources consistent at no level
        with pytest.raises(GomvsError, match="dyn_two_view_level"):
            fusion.make_conf("default", dyn_two_view_level=bad)


def test_surface_seen_by_two_views_is_fused_without_its_outliers(tmp_path):
    """Each view with one source (a surface two views see): the release's rule keeps nothing, the
    two-view rule keeps the close agreements at the right place and none of the outliers."""
    sc = bench.make_scene(6, SIZE, n_src=1, seed=4, noise=2e-4, outliers=0.05)
    sigma = 2e-4 * float(np.median(np.concatenate([g[g > 0] for g in sc["gt"]])))
    args = (sc["depths"], sc["confs"], sc["cams"], sc["images"], sc["pairs"])
    assert all(len(s) == 1 for s in sc["pairs"].values())
    release = fusion.fuse_arrays(*args, fusion.make_conf("tnt", conf_thresh=0.0))
    assert len(release["xyz"]) == 0
    out = fusion.fuse_arrays(*args, fusion.make_conf("default", conf_thresh=0.0, **FOR_TRAINING_FREE))
    s = bench.score(out["xyz"], bench.gt_points(sc, step=2, every=1), 3 * sigma)
    assert s["completeness"] > 0.5 and s["accuracy"] < 2 * sigma, s
    assert _outliers_kept(sc, out) == 0.0
    assert set(np.unique(out["count"])) == {2}
    # In a workspace the depth manifest's method decides: on for the training-free methods only.
    for method, kept in (("classic", True), ("gomvs", False)):
        ws = Workspace(bench.write_workspace(sc, tmp_path / method))
        run = ws.begin("depth", {"synthetic": method}, {"sfm": ws.key("sfm")})
        for v in range(len(sc["cams"])):
            write_pfm(run.out("depth", f"{view_name(v)}.pfm"), sc["depths"][v])
        run.commit({"method": method})
        if kept:
            res = fusion.run(ws, fusion.make_conf("default", conf_thresh=0.0))
            assert res.manifest["options"]["dyn_two_view"] is True
            assert res.manifest["stats"]["points"] == len(out["xyz"])
        else:
            with pytest.raises(GomvsError, match="kept no points"):
                fusion.run(ws, fusion.make_conf("default", conf_thresh=0.0))


def test_dynamic_parallax_aware_on_a_narrow_baseline():
    """A video-like walk (8 views over a few degrees: ~10 px of parallax per unit log-depth, so 1 %
    depth noise is 0.1 px): the release's fixed 1/1300 depth levels keep a small share of the
    right depth, the parallax-aware levels (the default) most of it, and still no outliers."""
    rng = np.random.default_rng(7)
    cams = bench.helix_cameras(8, (160, 120), turns=0.01)
    sc = dict(cams=cams, gt=[], depths=[], confs=[], images=[], outliers=[], pairs=bench.view_pairs(cams, 4))
    for cam in cams:
        gt, pts = bench.ray_cast(cam, (120, 160))
        d, c, o = bench.perturb(gt, rng, NOISE, 0.05)
        for k, v in (("gt", gt), ("depths", d), ("confs", c), ("images", bench.texture(pts)), ("outliers", o)):
            sc[k].append(v)
    inliers = sum(int(((g > 0) & ~o).sum()) for g, o in zip(sc["gt"], sc["outliers"]))
    sigma = _sigma(sc)
    kept = {}
    aware = FOR_TRAINING_FREE["dyn_depth_cap"]  # the default for the training-free methods' maps
    for cap in (0.0, aware):
        out = fusion.fuse_arrays(sc["depths"], sc["confs"], cams, sc["images"], sc["pairs"],
                                 fusion.make_conf("default", dyn_depth_cap=cap, min_views=3))
        kept[cap] = len(out["xyz"]) / inliers
        assert _outliers_kept(sc, out) <= 0.005
        assert bench.surface_distance(out["xyz"].astype(np.float64)).mean() < 0.5 * sigma
    assert kept[0.0] < 0.3 < 0.5 < kept[aware], kept  # measured 0.22 -> 0.67


def test_two_view_rule_drops_a_point_another_source_sees_through():
    """One agreeing source keeps a point only if no other source sees past it: a second source whose
    depth lies 50 % beyond every point vetoes it; one whose depth lies in front (an occluder) does not."""
    sc = bench.make_scene(6, SIZE, n_src=1, seed=4, noise=2e-4, outliers=0.0)
    n = len(sc["cams"])
    conf = fusion.make_conf("default", conf_thresh=0.0, **FOR_TRAINING_FREE)
    kept = {}
    for far in (1.0, 1.5, 0.5):
        # every view v has sources [v+1 (clean), v+2 (its depth scaled by `far`)]: the scaled copies
        # live under new view ids n..2n-1 so that each view's own map stays clean
        depths = list(sc["depths"]) + [d * far for d in sc["depths"]]
        pairs = {v: [(v + 1) % n, n + (v + 2) % n] for v in range(n)}
        out = fusion.fuse_arrays(depths, None, sc["cams"] * 2, sc["images"] * 2, pairs, conf)
        kept[far] = int((out["view"] < n).sum())
    # seen through: one source is not enough (what is left is where the second source has no depth
    # there, so it cannot see through; measured 0.11 of the clean count)
    assert kept[1.5] < 0.2 * kept[1.0], kept
    assert kept[0.5] > 0.9 * kept[1.0], kept  # an occluder in front vetoes nothing


def test_an_inconsistent_source_with_infinite_depth_does_not_poison_the_average(scene, monkeypatch):
    """A reprojection that lands on a source's camera plane gives an infinite or NaN depth there; it
    is not consistent, so it must not enter the kept point's depth average (inf * 0 = NaN did)."""
    real, calls = ff.reproject, [0]

    def with_infinities(*a, **k):  # every other source: some pixels never consistent, depth inf / NaN
        out = real(*a, **k)
        calls[0] += 1
        if calls[0] % 2:
            out.ep2[::7], out.depth[::7] = float("inf"), float("nan")
            out.ep2[3::7], out.depth[3::7] = float("inf"), float("inf")
        return out

    monkeypatch.setattr(ff, "reproject", with_infinities)
    conf = fusion.make_conf("default", **NOISE_CONFS["dynamic"])
    out = fusion.fuse_arrays(scene["depths"], scene["confs"], scene["cams"], scene["images"], scene["pairs"], conf)
    assert len(out["xyz"]) > 1000 and np.isfinite(out["xyz"]).all()


def test_photometric_stage_order():
    """The release's per-stage test: conf_3 > t2, conf_1 > t1, conf_2 > t0 (its table's order)."""
    d = np.ones((1, 4), np.float32)
    c1 = np.array([[0.9, 0.9, 0.1, 0.9]], np.float32)
    c2 = np.array([[0.9, 0.9, 0.9, 0.1]], np.float32)
    c3 = np.array([[0.9, 0.1, 0.9, 0.9]], np.float32)
    m = ff.photometric_mask(d, None, 0.0, (c1, c2, c3), (0.5, 0.5, 0.5))
    np.testing.assert_array_equal(m, [[True, False, False, False]])
    m = ff.photometric_mask(d, None, 0.0, (c1, c2, c3), (0.05, 0.05, 0.5))  # t0 on conf_2, t1 on conf_1
    np.testing.assert_array_equal(m, [[True, False, True, True]])


def test_dynamic_matches_the_release_restatement(tmp_path):
    """Release thresholds on low-noise input: the same pixels survive and the same points come out
    as the release's per-pair numpy/cv2.remap algorithm (benchmarks/bench_fusion.py)."""
    sc = bench.make_scene(6, SIZE, n_src=4, seed=5, noise=0.001, outliers=0.05)
    root = bench.write_workspace(sc, tmp_path / "ws")
    rel = bench.release_dynamic_fusion(root, conf_thresh=0.03, thres_view=3)
    conf = fusion.make_conf("default", min_views=3, dyn_depth_cap=0.0)  # the release's fixed depth levels
    cams = [Workspace(root).camera(v) for v in range(6)]  # the same (text-rounded) cameras
    depths = [read_pfm(root / "depth" / f"{view_name(v)}.pfm") for v in range(6)]
    ours = fusion.fuse_arrays(depths, sc["confs"], cams, sc["images"], sc["pairs"], conf)
    a = set(zip(ours["view"].tolist(), ours["pixel"].tolist()))
    b = set(zip(rel["view"].tolist(), rel["pixel"].tolist()))
    assert len(b) > 5000
    assert len(a ^ b) <= 0.005 * len(a | b)  # float rounding at the threshold boundaries only
    key = lambda o: {k: i for i, k in enumerate(zip(o["view"].tolist(), o["pixel"].tolist()))}  # noqa: E731
    ka, kb = key(ours), key(rel)
    common = list(a & b)
    ia = np.array([ka[c] for c in common])
    ib = np.array([kb[c] for c in common])
    np.testing.assert_allclose(ours["xyz"][ia], rel["xyz"][ib], atol=1e-4 * 6, rtol=0)
    np.testing.assert_array_equal(ours["rgb"][ia], rel["rgb"][ib])


def test_stream_cache_reads_each_view_once(scene):
    conf = fusion.make_conf("default", **NOISE_CONFS["standard"])
    args = (scene["depths"], scene["confs"], scene["cams"], scene["images"], scene["pairs"])
    out = fusion.fuse_arrays(*args, conf)
    assert out["stats"]["reads"] == len(scene["cams"])
    tiny = fusion.fuse_arrays(*args, fusion.make_conf("default", **NOISE_CONFS["standard"], cache_mb=0))
    assert tiny["stats"]["reads"] > len(scene["cams"])  # no cache: sources are re-read...
    np.testing.assert_array_equal(np.sort(tiny["pixel"]), np.sort(out["pixel"]))  # ...same result


def test_depth_smaller_than_image_is_rescaled(scene):
    """Depth maps at half the image size: K is scaled (Camera.scaled), the cloud stays on the surface."""
    sigma = _sigma(scene)
    half = [d[::2, ::2] for d in scene["depths"]]
    confs = [c[::2, ::2] for c in scene["confs"]]
    conf = fusion.make_conf("default", **NOISE_CONFS["standard"])
    out = fusion.fuse_arrays(half, confs, scene["cams"], scene["images"], scene["pairs"], conf)
    assert len(out["xyz"]) > 0.5 * sum(int((d > 0).sum()) for d in half)
    assert bench.surface_distance(out["xyz"].astype(np.float64)).mean() < 1.5 * sigma


def test_cam_for_another_size_is_a_clear_error(scene):
    cams = [c.scaled(4.0) for c in scene["cams"]]
    with pytest.raises(GomvsError, match="principal point"):
        fusion.fuse_arrays(scene["depths"], scene["confs"], cams, None, scene["pairs"], fusion.FuseConf())


def test_presets_and_overrides():
    assert fusion.make_conf("dtu").method == "o3d" and fusion.make_conf("dtu").min_views == 3
    assert fusion.make_conf("tnt", scene="Horse").stage_conf_thresh == (0.4, 0.3, 0.2)
    c = fusion.make_conf("tnt", conf_thresh=0.2)  # an explicit product threshold replaces the stage ones
    assert c.stage_conf_thresh is None and c.conf_thresh == 0.2
    c = fusion.make_conf("eth3d", min_views=1, rel_depth=None)
    assert (c.method, c.min_views, c.rel_depth) == ("standard", 1, 0.01)
    assert "device" not in c.options() and c.options()["min_views"] == 1
    with pytest.raises(GomvsError, match="unknown fusion preset"):
        fusion.make_conf("colmap")
    with pytest.raises(GomvsError, match="unknown Tanks"):
        fusion.make_conf("tnt", scene="Nowhere")


# ----------------------------------------------------------------------------- the stage on a workspace
@pytest.fixture()
def workspace(scene, tmp_path):
    return bench.write_workspace(scene, tmp_path / "ws")


def test_stage_writes_cloud_manifest_preview(workspace, scene):
    from click.testing import CliRunner

    from gomvs_cli.main import cli

    args = ["fuse", "-w", str(workspace), "--preset", "eth3d", "--conf-thresh", "0.03", "--rel-depth", "0.04",
            "--reproj-px", "2"]
    res = CliRunner().invoke(cli, args)
    assert res.exit_code == 0, res.output
    ws = Workspace(workspace)
    m = ws.manifest("fuse")
    assert m["options"]["method"] == "standard" and m["options"]["rel_depth"] == 0.04
    assert m["options"]["preset"] == "eth3d" and m["upstream"]["depth"] == ws.key("depth")
    cloud = read_ply(ws.fused_path)
    assert len(cloud["xyz"]) == m["stats"]["points"] > 1000
    assert cloud["views"].min() >= 3 and 0.5 <= cloud["confidence"].min() <= cloud["confidence"].max() <= 1.0
    assert bench.surface_distance(cloud["xyz"]).mean() < 1.5 * _sigma(scene)
    with open(ws.fused_path, "rb") as f:  # float32 coordinates, as ETH3D's evaluator needs
        head = f.read(400).decode("latin-1")
    assert "property float x" in head and "binary_little_endian" in head and "property uchar red" in head
    import cv2

    prev = cv2.imread(str(ws.path("fuse", "preview.png")))
    assert prev.shape[1] == 2 * 640 and ((prev != 32).any(2)).mean() > 0.05  # both panels show the cloud
    # cache: the same options are a hit, a changed threshold reruns
    assert CliRunner().invoke(cli, args).exit_code == 0 and ws.manifest("fuse")["key"] == m["key"]
    assert CliRunner().invoke(cli, args[:-1] + ["1.5"]).exit_code == 0
    assert ws.manifest("fuse")["key"] != m["key"]


def test_missing_depth_map_is_skipped_with_a_warning(workspace, monkeypatch):
    warnings = []
    monkeypatch.setattr(log, "warn", warnings.append)
    forget_file_records(workspace, "depth")  # the reader's tolerance, not the manifest's records
    (workspace / "depth" / f"{view_name(3)}.pfm").unlink()
    fusion.run(Workspace(workspace), fusion.make_conf("default", **NOISE_CONFS["standard"]))
    assert any("no depth map" in w and "3" in w for w in warnings)
    assert Workspace(workspace).manifest("fuse")["stats"]["views"] == 7


def test_everything_filtered_is_an_error_not_an_empty_file(workspace):
    ws = Workspace(workspace)
    with pytest.raises(GomvsError, match="--conf-thresh"):
        fusion.run(ws, fusion.make_conf("default", conf_thresh=1.5))
    assert not ws.fused_path.exists() and ws.manifest("fuse") is None
    with pytest.raises(GomvsError, match="--min-views"):
        fusion.run(ws, fusion.make_conf("default", method="standard", min_views=50))
    assert not ws.fused_path.exists()


def test_bad_confidence_and_cam_files(workspace):
    ws = Workspace(workspace)
    forget_file_records(workspace, "depth")  # the readers' own checks, not the manifest's records
    forget_file_records(workspace, "sfm")
    write_pfm(workspace / "confidence" / f"{view_name(2)}.pfm", np.ones((10, 10), np.float32))
    with pytest.raises(GomvsError, match="confidence is 10x10"):
        fusion.run(ws, fusion.FuseConf())
    (workspace / "confidence" / f"{view_name(2)}.pfm").unlink()  # missing confidence: unfiltered, fine
    cam = ws.camera(1)
    write_cam(ws.cam_path(1), cam.scaled(3.0))
    with pytest.raises(GomvsError, match="principal point"):
        fusion.run(ws, fusion.FuseConf())
    assert not ws.fused_path.exists()
    json.dumps(fusion.FuseConf().options())  # manifest options are plain JSON


def test_per_stage_confidences_in_the_stage(workspace, monkeypatch):
    """tnt preset: without _1/_2/_3 files the product is tested (with a warning); with them, the
    release's per-stage rule decides (a view whose stage-1 confidence is low contributes nothing)."""
    from click.testing import CliRunner

    from gomvs_cli.main import cli

    warnings = []
    monkeypatch.setattr(log, "warn", warnings.append)
    noise = ["--dyn-depth-base", "0.004", "--min-views", "3"]
    ws = Workspace(workspace)
    fusion.run(ws, fusion.make_conf("tnt", dyn_depth_base=0.004, min_views=3))
    assert any("per-stage" in w for w in warnings)
    n_all = ws.manifest("fuse")["stats"]["points"]
    for v in range(8):
        c = read_pfm(workspace / "confidence" / f"{view_name(v)}.pfm")
        for k in (1, 2, 3):
            write_pfm(workspace / "confidence" / f"{view_name(v)}_{k}.pfm",
                      c * 0 + (0.1 if (v == 0 and k == 1) else 0.9))
    res = CliRunner().invoke(cli, ["fuse", "-w", str(workspace), "--preset", "tnt", *noise, "--force"])
    assert res.exit_code == 0, res.output
    m = ws.manifest("fuse")
    assert m["options"]["stage_conf_thresh"] == [0.3, 0.3, 0.3]
    view0 = int((read_pfm(workspace / "depth" / f"{view_name(0)}.pfm") > 0).sum())
    assert m["stats"]["photometric"] == m["stats"]["pixels"] - view0
    assert 0.6 * n_all < m["stats"]["points"] < n_all
    bad = CliRunner().invoke(cli, ["fuse", "-w", str(workspace), "--stage-conf-thresh", "0.3,0.3"])
    assert bad.exit_code == 1 and "three numbers" in bad.output
