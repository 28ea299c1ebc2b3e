"""`gomvs eval --dtu`: the official DTU protocol on synthetic GT written in DTU's own file formats.

The reference below is an independent brute-force restatement of the MATLAB code
(reference/evaluation.md 1.1): literal 60 mm blocks for MaxDistCP, dense distance matrices for the
nearest neighbours, MATLAB rounding written with floor/ceil, the sequential reducePts_haa loop.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import scipy.io
from click.testing import CliRunner
from plyfile import PlyData, PlyElement
from scipy.spatial import cKDTree

from gomvs_cli.main import cli
from pipelines import io
from pipelines.evaluate import dtu
from pipelines.evaluate.points import mesh_supsamp, reduce_points

BB = np.array([[-50.0, -50.0, -10.0], [50.0, 50.0, 40.0]])
PLANE = np.array([0.01, 0.0, 1.0, 0.2])  # above <=> z + 0.01 x + 0.2 > 0: the floor counts for x > -20


# ------------------------------------------------------------------------------ synthetic scene
def _hemisphere(rng, spacing, radius=25.0):
    n = int(2 * np.pi * radius**2 / spacing**2)
    i = np.arange(n) + 0.5
    z = i / n  # uniform in z on a hemisphere = uniform area (Archimedes)
    phi = i * np.pi * (3 - np.sqrt(5)) + rng.uniform(0, 2 * np.pi)
    r = np.sqrt(1 - z**2)
    return radius * np.c_[r * np.cos(phi), r * np.sin(phi), z]


def _floor(rng, spacing, r0, r1):
    g = np.arange(-r1, r1, spacing) + rng.uniform(0, spacing)  # no grid-aligned (tie) coordinates
    x, y = np.meshgrid(g, g + 0.013 * spacing)
    p = np.c_[x.ravel(), y.ravel(), np.full(x.size, 0.0371)]
    r = np.linalg.norm(p[:, :2], axis=1)
    return p[(r > r0) & (r <= r1)]


def make_gt(root: Path, scan: int, seed: int = 0) -> np.ndarray:
    """ObsMask{scan}_10.mat, Plane{scan}.mat, stl{scan:03d}_total.ply; returns the stl points."""
    rng = np.random.default_rng(seed)
    stl = np.concatenate([_hemisphere(rng, 0.7), _floor(rng, 0.7, 25.0, 40.0)])
    res = 1.0
    shape = tuple(((BB[1] - BB[0]) / res).astype(int) + 1)  # (101, 101, 51)
    c = BB[0] + np.stack(np.meshgrid(*[np.arange(s) for s in shape], indexing="ij"), -1) * res
    rad = np.linalg.norm(c, axis=-1)
    mask = (((np.abs(rad - 25) <= 3) & (c[..., 2] >= -3))
            | ((np.abs(c[..., 2]) <= 3) & (np.linalg.norm(c[..., :2], axis=-1) <= 35)))
    (root / "ObsMask").mkdir(parents=True, exist_ok=True)
    (root / "Points" / "stl").mkdir(parents=True, exist_ok=True)
    scipy.io.savemat(root / "ObsMask" / f"ObsMask{scan}_10.mat",
                     {"ObsMask": mask, "BB": BB, "Res": np.array([[res]])})
    scipy.io.savemat(root / "ObsMask" / f"Plane{scan}.mat", {"P": PLANE.reshape(4, 1)})
    io.write_ply(root / "Points" / "stl" / f"stl{scan:03d}_total.ply", stl)
    return io.read_ply(root / "Points" / "stl" / f"stl{scan:03d}_total.ply")["xyz"]


def make_recon(seed: int = 1, spacing: float = 1.2) -> np.ndarray:
    """Dome with a missing cap (x >= 15), 0.05 mm noise, a floor beyond the mask, outliers."""
    rng = np.random.default_rng(seed)
    dome = _hemisphere(rng, spacing)
    dome = dome[dome[:, 0] < 15]
    dome += dome / 25 * rng.normal(0, 0.05, (len(dome), 1))
    floor = _floor(rng, spacing, 25.0, 48.0)
    floor[:, 2] += rng.normal(0, 0.05, len(floor))
    floor = floor[cKDTree(dome).query(floor)[0] > 0.5]  # keep the reduction a no-op where they meet
    surf = np.concatenate([dome, floor])
    inside = rng.uniform(BB[0], BB[1], (300, 3))
    d, _ = cKDTree(surf).query(inside)
    far = rng.uniform(150, 250, (100, 3))
    return np.concatenate([surf, inside[d > 0.6], far])


# ------------------------------------------------------------------------------ brute-force reference
def _nn_brute(frm: np.ndarray, to: np.ndarray) -> np.ndarray:
    out = np.empty(len(frm))
    t2 = (to**2).sum(1)
    for a in range(0, len(frm), 512):
        f = frm[a:a + 512]
        d2 = (f**2).sum(1)[:, None] + t2[None] - 2 * f @ to.T
        j = d2.argmin(1)
        out[a:a + 512] = np.linalg.norm(f - to[j], axis=1)  # exact distance of the chosen neighbour
    return out


def _maxdistcp_ref(to, frm, bb, maxd=60.0):
    dist = np.full(len(frm), maxd)
    rng = np.floor((bb[1] - bb[0]) / maxd).astype(int)
    for x in range(rng[0] + 1):
        for y in range(rng[1] + 1):
            for z in range(rng[2] + 1):
                low = bb[0] + np.array([x, y, z]) * maxd
                high = low + maxd
                sel = np.all((frm >= low) & (frm < high), 1)
                cand = np.all((to >= low - maxd) & (to < high + maxd), 1)
                if sel.any() and cand.any():
                    dist[sel] = _nn_brute(frm[sel], to[cand])
    return dist


def dtu_reference(data, stl, mask, bb, res, plane):
    v = (data - bb[0]) / res + 1
    q = np.where(v >= 0, np.floor(v + 0.5), np.ceil(v - 0.5)).astype(int)
    ok = np.all((q >= 1) & (q <= np.array(mask.shape)), 1)
    in_mask = np.zeros(len(data), bool)
    in_mask[ok] = mask[q[ok, 0] - 1, q[ok, 1] - 1, q[ok, 2] - 1]
    above = np.c_[stl, np.ones(len(stl))] @ plane > 0
    d_data = _maxdistcp_ref(stl, data, bb)[in_mask]
    d_stl = _maxdistcp_ref(data, stl, bb)[above]
    acc, comp = d_data[d_data < 20], d_stl[d_stl < 20]
    return {"accuracy": acc.mean(), "completeness": comp.mean(), "accuracy_median": np.median(acc),
            "completeness_median": np.median(comp), "n_in_mask": int(in_mask.sum()), "n_accuracy": len(acc),
            "n_completeness": len(comp)}


def reduce_reference(pts, dst, order):
    """reducePts_haa literally: walk the order; a still-kept point removes its neighbours (<= dst)."""
    nbrs = cKDTree(pts).query_ball_point(pts, dst)
    keep = np.ones(len(pts), bool)
    for i in order:
        if keep[i]:
            keep[nbrs[i]] = False
            keep[i] = True
    return keep


# ------------------------------------------------------------------------------ fixtures
@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("dtu")
    stl = make_gt(root / "gt", 3)
    data = make_recon()
    io.write_ply(root / "rec.ply", data)
    data = io.read_ply(root / "rec.ply")["xyz"]  # float32 on disk, as the evaluator reads it
    m = scipy.io.loadmat(root / "gt" / "ObsMask" / "ObsMask3_10.mat")
    ref = dtu_reference(data, stl, m["ObsMask"].astype(bool), m["BB"], float(m["Res"][0, 0]), PLANE)
    return {"root": root, "gt": root / "gt", "stl": stl, "data": data, "ref": ref}


def _eval(args):
    r = CliRunner().invoke(cli, ["-q", "eval", *map(str, args)])
    return r


# ------------------------------------------------------------------------------ tests
@pytest.fixture(params=["c", "numpy"])
def kernels(request, monkeypatch):
    """Both implementations of the per-point loops: the C kernels and the numpy fallback."""
    from pipelines.evaluate import native

    monkeypatch.setenv("GOMVS_NATIVE", "1" if request.param == "c" else "0")
    native.reset()
    if request.param == "c" and native.lib() is None:
        pytest.skip("no C compiler: only the numpy path exists here")
    yield request.param
    native.reset()


@pytest.mark.parametrize("dst,grid", [(0.2, False), (0.25, True)])
def test_reduction_equals_sequential_greedy(dst, grid, kernels):
    rng = np.random.default_rng(7)
    if grid:  # exact binary coordinates: neighbours at exactly dst test the "<=" boundary
        g = np.arange(0, 10, 0.25)
        x, y = np.meshgrid(g, g)
        pts = np.c_[x.ravel(), y.ravel(), np.zeros(x.size)]
        pts = np.concatenate([pts, pts[:300]])  # exact duplicates too
    else:  # clusters, duplicates and a dense sheet
        sheet = np.c_[rng.uniform(0, 5, (12000, 2)), rng.normal(0, 0.03, 12000)]
        pts = np.concatenate([sheet, sheet[:2000] + rng.normal(0, 0.01, (2000, 3)), sheet[:500]])
    for s in range(2):
        order = np.random.default_rng(s).permutation(len(pts))
        ours = reduce_points(pts, dst, order=order)
        assert np.array_equal(ours, reduce_reference(pts, dst, order))
        kept = pts[ours]
        assert cKDTree(kept).query(kept, k=2)[0][:, 1].min() > dst  # pairwise > dst
        assert cKDTree(kept).query(pts)[0].max() <= dst  # maximal: every point is covered
    assert np.array_equal(reduce_points(pts, dst, seed=5), reduce_points(pts, dst, seed=5))


def test_reduction_of_a_wide_cloud_with_far_points(kernels):
    """Points 1e5 x the radius apart and clusters far from the origin: the C kernel's cells (side
    just above dst, offset by the cloud's minimum) must not lose a neighbour to rounding."""
    rng = np.random.default_rng(3)
    base = np.array([1e4, -2e4, 3e3])
    blob = base + rng.uniform(0, 3, (20000, 3))
    pts = np.concatenate([blob, blob[:3000] + rng.normal(0, 0.05, (3000, 3)),
                          rng.uniform(-1e5, 1e5, (200, 3))])
    order = np.random.default_rng(9).permutation(len(pts))
    assert np.array_equal(reduce_points(pts, 0.2, order=order), reduce_reference(pts, 0.2, order))


def test_mask_uses_matlab_rounding_at_ties():
    mask = np.zeros((5, 5, 5), bool)
    mask[2, 1, 1] = True  # 1-based voxel (3, 2, 2)
    bb = np.array([[0.0, 0, 0], [4, 4, 4]])
    # x = 1.5 -> (1.5 + 1) = 2.5: MATLAB rounds to 3 (in the mask); numpy's half-to-even gives 2 (not)
    pts = np.array([[1.5, 1.0, 1.0], [1.49, 1.0, 1.0], [-0.5, 1, 1], [-0.51, 1, 1], [4.49, 1, 1]])
    got = dtu.in_obs_mask(pts, mask, bb, 1.0)
    assert got.tolist() == [True, False, False, False, False]
    np.testing.assert_array_equal(dtu.matlab_round(np.array([2.5, -2.5, 0.5, -0.5, 1.4999])),
                                  [3, -3, 1, -1, 1])


def test_mesh_supsamp_matches_loops():
    rng = np.random.default_rng(3)
    v = rng.uniform(0, 3, (40, 3))
    f = rng.integers(0, 40, (30, 3))
    f[0] = [1, 1, 2]  # degenerate: adds nothing
    ours = mesh_supsamp(v, f, 0.2)
    ref = []
    for a, b, c in f:
        e1, e2 = v[b] - v[a], v[c] - v[a]
        l1, l2, a2 = np.linalg.norm(e1), np.linalg.norm(e2), np.linalg.norm(np.cross(e1, e2))
        if a2 == 0:
            continue
        thr = 0.2 * np.sqrt(l1 * l2 / a2)
        n1, n2 = int(np.floor(l1 / thr)), int(np.floor(l2 / thr))
        if n1 == 0 or n2 == 0:  # k = (c + 0.5) / 0 = inf: nothing passes k1 + k2 < 1
            continue
        for c1 in range(n1 + 1):
            for c2 in range(n2 + 1):
                k1, k2 = (c1 + 0.5) / n1, (c2 + 0.5) / n2
                if k1 + k2 < 1:
                    ref.append(k1 * e1 + k2 * e2 + v[a])
    assert len(ours) == len(ref) > 300
    np.testing.assert_allclose(np.sort(ours, 0), np.sort(np.array(ref), 0), atol=1e-12)


def test_sparse_cloud_matches_reference_exactly(scene, tmp_path):
    """Reduction is a no-op here (1.2 mm spacing), so the score is deterministic: 1e-6 mm agreement."""
    assert reduce_points(scene["data"], 0.2).all()
    r = _eval([scene["root"] / "rec.ply", "--dtu", scene["gt"], "--scan", "3", "-o", tmp_path / "rep"])
    assert r.exit_code == 0, r.output
    rep = json.loads((tmp_path / "rep" / "report.json").read_text())
    s, ref = rep["results"][0]["scores"], scene["ref"]
    for k in ("accuracy", "completeness", "accuracy_median", "completeness_median"):
        assert abs(s[k] - ref[k]) < 1e-6, (k, s[k], ref[k])
    for k in ("n_in_mask", "n_accuracy", "n_completeness"):
        assert s[k] == ref[k]
    assert abs(s["overall"] - (ref["accuracy"] + ref["completeness"]) / 2) < 1e-6
    # the missing cap costs completeness, the outliers in the mask cost accuracy (sanity of the scene)
    assert 0.03 < s["accuracy"] < 1.0 and s["completeness"] > s["accuracy"]
    assert ({"scan003_accuracy.ply", "scan003_completeness.ply", "scan003_cumulative.png"}
            <= set(rep["results"][0]["files"]))
    vis = io.read_ply(tmp_path / "rep" / "scan003_completeness.ply")
    below = np.c_[vis["xyz"], np.ones(len(vis["xyz"]))] @ PLANE <= 0
    assert (vis["rgb"][below] == [0, 0, 255]).all()  # below the plane: blue, as DTUeval-python
    assert "scan003" in r.output and "| scan003 |" in (tmp_path / "rep" / "report.md").read_text()


def test_dense_cloud_reduction_active(scene):
    """Duplicated + jittered points: the reduction works; same order -> same numbers as the
    sequential reference; different seeds stay within the official run-to-run spread."""
    rng = np.random.default_rng(11)
    base = scene["data"]
    dense = np.concatenate([base, base + rng.normal(0, 0.06, base.shape),
                            base + rng.normal(0, 0.06, base.shape)])
    gt = dtu.load_gt(scene["gt"], 3)
    runs = [dtu.evaluate(dense, gt, seed=s, source="dense")["scores"] for s in range(3)]
    assert runs[0]["n_reduced"] < 0.8 * len(dense)
    order = np.random.default_rng(0).permutation(len(dense))
    kept = dense[reduce_reference(dense, 0.2, order)]
    ref = dtu_reference(kept, scene["stl"], gt.obs_mask, gt.bb, gt.res, PLANE)
    assert runs[0]["n_reduced"] == len(kept)
    for k in ("accuracy", "completeness"):
        assert abs(runs[0][k] - ref[k]) < 1e-6
        vals = np.array([r[k] for r in runs])
        assert np.ptp(vals) / vals.mean() < 0.02  # seeds differ a little, as the official runs do


def test_mesh_without_faces_double_ply_and_mesh_mode(scene, tmp_path):
    data = scene["data"]
    gt = dtu.load_gt(scene["gt"], 3)
    want = dtu.evaluate(data, gt, source="x")["scores"]
    # double-precision vertices and an empty face element: read correctly, treated as points
    v = np.empty(len(data), [("x", "<f8"), ("y", "<f8"), ("z", "<f8")])
    v["x"], v["y"], v["z"] = data.T
    f = np.empty(0, [("vertex_indices", "i4", (3,))])
    PlyData([PlyElement.describe(v, "vertex"), PlyElement.describe(f, "face")]).write(str(tmp_path / "m.ply"))
    r = _eval([tmp_path / "m.ply", "--dtu", scene["gt"], "--scan", "3", "-o", tmp_path / "o", "--no-clouds",
               "--no-plots"])
    assert r.exit_code == 0, r.output
    got = json.loads((tmp_path / "o" / "report.json").read_text())["results"][0]["scores"]
    assert abs(got["accuracy"] - want["accuracy"]) < 1e-9
    assert abs(got["completeness"] - want["completeness"]) < 1e-9
    # a real mesh: one 10x10 mm square at z = 0.3 over the floor, up-sampled like MeshSupSamp
    sq = np.array([[-40.0, -5, 0.3], [-30, -5, 0.3], [-30, 5, 0.3], [-40, 5, 0.3]]) + [0.0123, 0.0077, 0]
    tri = np.array([[0, 1, 2], [0, 2, 3]])
    pts = np.concatenate([sq, mesh_supsamp(sq, tri, 0.2)])
    vv = np.empty(4, [("x", "<f4"), ("y", "<f4"), ("z", "<f4")])
    vv["x"], vv["y"], vv["z"] = sq.T.astype(np.float32)
    ff = np.empty(2, [("vertex_indices", "i4", (3,))])
    ff["vertex_indices"] = tri
    PlyData([PlyElement.describe(vv, "vertex"),
             PlyElement.describe(ff, "face")]).write(str(tmp_path / "sq.ply"))
    r = _eval([tmp_path / "sq.ply", "--dtu", scene["gt"], "--scan", "3", "-o", tmp_path / "o2", "--no-plots"])
    assert r.exit_code == 0, r.output
    got = json.loads((tmp_path / "o2" / "report.json").read_text())["results"][0]["scores"]
    pts32 = np.concatenate([sq.astype(np.float32).astype(np.float64),
                            mesh_supsamp(sq.astype(np.float32).astype(np.float64), tri, 0.2)])
    kept = pts32[reduce_points(pts32, 0.2, seed=0)]
    ref = dtu_reference(kept, scene["stl"], gt.obs_mask, gt.bb, gt.res, PLANE)
    assert len(pts) > 2000 and abs(got["accuracy"] - ref["accuracy"]) < 1e-6
    assert abs(got["completeness"] - ref["completeness"]) < 1e-6


def test_bad_input_is_one_line(scene, tmp_path):
    io.write_ply(tmp_path / "metres.ply", scene["data"] / 1000.0)  # wrong units: nothing in the mask
    r = _eval([tmp_path / "metres.ply", "--dtu", scene["gt"], "--scan", "3", "-o", tmp_path / "o"])
    assert r.exit_code == 1 and "world coordinates and in mm" in r.output and "nan" not in r.output.lower()
    assert "Traceback" not in r.output and len(r.output.strip().splitlines()) == 1
    r = _eval([scene["root"] / "rec.ply", "--dtu", scene["gt"], "--scan", "7", "-o", tmp_path / "o"])
    assert r.exit_code == 1 and "ObsMask7_10.mat" in r.output and len(r.output.strip().splitlines()) == 1
    gt2 = tmp_path / "gt2"
    make_gt(gt2, 3)
    (gt2 / "Points" / "stl" / "stl003_total.ply").unlink()
    r = _eval([scene["root"] / "rec.ply", "--dtu", gt2, "--scan", "3", "-o", tmp_path / "o"])
    assert r.exit_code == 1 and "stl003_total.ply" in r.output
    r = _eval([tmp_path / "nope.ply", "--dtu", scene["gt"], "--scan", "3"])
    assert r.exit_code == 1 and "nope.ply" in r.output


def test_several_scans_through_a_pattern(scene, tmp_path):
    make_gt(tmp_path / "gt", 1)
    make_gt(tmp_path / "gt", 2, seed=4)
    for s in (1, 2):
        io.write_ply(tmp_path / f"mvs{s:03d}_l3.ply", make_recon(seed=s))
    r = _eval([str(tmp_path / "mvs{scan:03d}_l3.ply"), "--dtu", tmp_path / "gt", "--scan", "1,2", "-o",
               tmp_path / "o", "--no-clouds", "--no-plots"])
    assert r.exit_code == 0, r.output
    rep = json.loads((tmp_path / "o" / "report.json").read_text())
    accs = [x["scores"]["accuracy"] for x in rep["results"]]
    assert len(accs) == 2 and abs(rep["mean"]["accuracy"] - np.mean(accs)) < 1e-12
    assert "| mean |" in (tmp_path / "o" / "report.md").read_text()


def test_maxdistcp_block_grid_semantics():
    """Points outside [BB0, BB0 + (floor((BB1-BB0)/60)+1)*60) keep 60, even when a GT point is near;
    inside, the exact nearest distance below 60 (literal blocks in the reference)."""
    rng = np.random.default_rng(2)
    bb = np.array([[0.0, 0.0, 0.0], [130.0, 70.0, 50.0]])  # grid: x < 180, y < 120, z < 60
    to = rng.uniform(-20, 200, (3000, 3))
    frm = np.concatenate([rng.uniform(-20, 200, (3000, 3)),
                          [[-0.3, 10, 10], [179.9, 10, 10], [180.0, 10, 10]]])
    got = dtu.max_dist_cp(cKDTree(to), frm, bb)
    ref = _maxdistcp_ref(to, frm, bb)
    close = ref < 60
    np.testing.assert_allclose(got[close], ref[close], atol=1e-12)
    assert (got[~close] == 60).all()
    assert got[-3] == 60 and got[-1] == 60 and got[-2] < 60  # x = -0.3 and x = 180 are outside the grid
