"""`gomvs eval --eth3d`: ETH3D's algorithm on walls seen by simulated laser scanners.

GT is written in ETH3D's own formats (scan PLYs in scanner frames + scan_alignment.mlp). The
reference is an independent brute-force restatement of reference/evaluation.md 2.3: every scan
point tested against every reconstruction point, per-cell averages with Python dicts.
"""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from plyfile import PlyData, PlyElement

from gomvs_cli.main import cli
from pipelines import io

TOLS = (0.01, 0.02, 0.05, 0.1, 0.2, 0.5)
SPACING = 0.008


def rotz(deg):
    a = np.deg2rad(deg)
    T = np.eye(4)
    T[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    return T


def wall(dist, half):
    g = np.arange(-half, half + 1e-9, SPACING) + 0.000137  # off any 1 cm cell boundary
    y, z = np.meshgrid(g, g + 0.000213)
    return np.c_[np.full(y.size, dist), y.ravel(), z.ravel()]


def _mlp(path: Path, names, mats):
    rows = "".join(f'  <MLMesh label="{n}" filename="{n}">\n   <MLMatrix44>\n'
                   + "".join(" ".join(f"{v:.17g}" for v in r) + " \n" for r in T)
                   + "</MLMatrix44>\n  </MLMesh>\n"
                   for n, T in zip(names, mats))
    path.write_text(f"<!DOCTYPE MeshLabDocument>\n<MeshLabProject>\n <MeshGroup>\n{rows} </MeshGroup>\n"
                    " <RasterGroup/>\n</MeshLabProject>\n")


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("eth3d")
    ev = root / "courtyard" / "dslr_scan_eval"
    ev.mkdir(parents=True)
    T1, T2 = rotz(30), rotz(-60)
    T1[:3, 3], T2[:3, 3] = (1, 2, 0.5), (4, -1, 0.2)
    s1, s2 = wall(3.0, 0.3), wall(2.0, 0.2)
    io.write_ply(ev / "scan1.ply", s1)
    io.write_ply(ev / "scan2.ply", s2)
    s1, s2 = io.read_ply(ev / "scan1.ply")["xyz"], io.read_ply(ev / "scan2.ply")["xyz"]  # as stored (float32)
    _mlp(ev / "scan_alignment.mlp", ["scan1.ply"], [T1])
    _mlp(root / "two_scans.mlp", ["courtyard/dslr_scan_eval/scan1.ply", "courtyard/dslr_scan_eval/scan2.ply"],
         [T1, T2])
    return {"root": root, "scene": root / "courtyard", "two": root / "two_scans.mlp",
            "scans": [(s1, T1), (s2, T2)]}


def glob(q, T):
    return q @ T[:3, :3].T + T[:3, 3]


def along_ray(q, delta):
    """Scanner-frame points moved by delta along their own laser ray (negative: toward the scanner)."""
    r = np.linalg.norm(q, axis=1, keepdims=True)
    return q / r * (r + np.reshape(delta, (-1, 1)))


# ------------------------------------------------------------------------------ brute-force reference
# The official program works in float32 (Eigen::Matrix4f, pcl::PointXYZ; SSE without FMA): every
# decision below (a cell, a relevant ray, d^2 <= t^2) is taken with float32 operations in the
# official order, written out scalar-column by scalar-column. Candidate pairs are found by brute
# force in float64 with a wide margin; only the float32 tests decide.
f4 = np.float32


def _sqdist(a, b):
    return np.maximum((a**2).sum(1)[:, None] + (b**2).sum(1)[None] - 2 * a @ b.T, 0)


def pcl_transform(q, T):
    """pcl::transformPointCloud's SSE kernel: x*c0 + (y*c1 + (z*c2 + c3)), float32."""
    q, T = q.astype(f4), T.astype(f4)
    out = np.empty_like(q)
    for i in range(3):
        out[:, i] = q[:, 0] * T[i, 0] + (q[:, 1] * T[i, 1] + (q[:, 2] * T[i, 2] + T[i, 3]))
    return out


def eigen_sum(a, b, c):
    return a + (b + c)  # Eigen's unrolled reduction of 3 terms


def eigen_to_scan(p, T):
    R, t = T[:3, :3].astype(f4), T[:3, 3].astype(f4)
    out = np.empty_like(p)
    for i in range(3):  # (R^T p)_i + (R^T (-t))_i
        ti = eigen_sum(R[0, i] * -t[0], R[1, i] * -t[1], R[2, i] * -t[2])
        out[:, i] = eigen_sum(R[0, i] * p[:, 0], R[1, i] * p[:, 1], R[2, i] * p[:, 2]) + ti
    return out


def sq(v):
    return eigen_sum(v[:, 0] * v[:, 0], v[:, 1] * v[:, 1], v[:, 2] * v[:, 2])


def official_cell(pts, voxel, shift):
    inv = f4(1.0 / float(f4(voxel)))
    return np.floor(pts.astype(f4) * inv + f4(shift)).astype(int)


def _azimuth_cell(a):
    f = a / f4(2 * np.pi / 2048)
    return np.trunc(f).astype(int) - (f < 0)


def _inclination_cell(c):
    i = np.trunc(c / f4(np.pi / 1024)).astype(int)
    return np.clip(i - (i < 0), 0, 1023)


def _angles(v, r):
    az = np.arctan2(v[:, 1].astype(float), v[:, 0].astype(float)).astype(f4)
    inc = np.arccos(np.clip((v[:, 2] / r).astype(float), -1, 1)).astype(f4)
    return az, inc


def eth3d_reference(rec, scans, tols, voxel=0.01, r0=0.001125, div=0.011):
    rec = rec.astype(f4)
    tol2 = f4(np.asarray(tols)) * f4(np.asarray(tols))
    gt = np.concatenate([pcl_transform(q, T) for q, T in scans])
    # nearest reconstruction point by exhaustive search, its squared distance as FLANN sums it
    near = np.concatenate([_sqdist(g, rec.astype(float)).argmin(1)
                           for g in np.array_split(gt.astype(float), len(gt) // 512 + 1)])
    dv = gt - rec[near]
    d2_gt = (dv[:, 0] * dv[:, 0] + dv[:, 1] * dv[:, 1]) + dv[:, 2] * dv[:, 2]
    d2 = np.full(len(rec), np.inf, f4)
    front = np.zeros(len(rec), bool)
    tan_div = f4(np.tan(float(f4(np.pi / 180) * f4(div))))
    for q, T in scans:
        q = q.astype(f4)
        qn = np.sqrt(sq(q))
        q, qn = q[qn > 0], qn[qn > 0]
        qh = q / qn[:, None]
        qh64 = q / np.linalg.norm(q.astype(float), axis=1)[:, None]
        q_az, q_inc = _angles(q, qn)
        q_ca, q_ci = np.mod(_azimuth_cell(q_az), 2048), _inclination_cell(q_inc)
        ps = eigen_to_scan(rec, T)
        rs = np.sqrt(sq(ps))
        beam = f4(r0) + rs * tan_div
        p_az, p_inc = _angles(ps, rs)
        rh = np.sqrt(ps[:, 0] * ps[:, 0] + ps[:, 1] * ps[:, 1])
        vert = np.where(beam >= rs, f4(np.pi), np.arcsin(np.minimum(beam / rs, 1).astype(float)).astype(f4))
        hor = np.where((beam >= rs) | (beam >= rh), f4(np.pi),
                       np.arcsin(np.minimum(beam / rh, 1).astype(float)).astype(f4))
        a_lo, a_hi = _azimuth_cell(p_az - hor), _azimuth_cell(p_az + hor)
        i_lo, i_hi = _inclination_cell(p_inc - vert), _inclination_cell(p_inc + vert)
        for a in range(0, len(ps), 256):
            p = ps[a:a + 256].astype(float)
            dot64 = p @ qh64.T  # float64 directions: |p|^2 - dot^2 cancels, float32 ones would not do
            perp64 = (p**2).sum(1)[:, None] - dot64**2
            cand = np.argwhere(perp64 <= (beam[a:a + 256, None].astype(float) * 1.01) ** 2 + 1e-12)
            i, j = cand[:, 0] + a, cand[:, 1]
            pi_, u = ps[i], qh[j]
            dot = eigen_sum(u[:, 0] * pi_[:, 0], u[:, 1] * pi_[:, 1], u[:, 2] * pi_[:, 2])
            rel = (dot >= 0) & (sq(pi_ - dot[:, None] * u) <= beam[i] * beam[i])
            width = a_hi[i] - a_lo[i]
            rel &= ((q_ci[j] >= i_lo[i]) & (q_ci[j] <= i_hi[i])
                    & ((width >= 2047) | (np.mod(q_ca[j] - a_lo[i], 2048) <= width)))
            i, j, dot = i[rel], j[rel], dot[rel]
            np.minimum.at(d2, i, sq(q[j] - ps[i]))
            front[i[dot < qn[j]]] = True

    out = []
    gt_cells = {s: [(s, *c) for c in map(tuple, official_cell(gt, voxel, s))] for s in (0.0, 0.5)}
    rec_cells = {s: [(s, *c) for c in map(tuple, official_cell(rec, voxel, s))] for s in (0.0, 0.5)}
    for t2 in tol2:
        comp_cells = defaultdict(lambda: [0, 0])
        for s in (0.0, 0.5):
            for key, ok in zip(gt_cells[s], d2_gt <= t2):
                comp_cells[key][0] += ok
                comp_cells[key][1] += 1
        comp = np.mean([a / b for a, b in comp_cells.values()])
        acc_cells = defaultdict(lambda: [0, 0])
        for s in (0.0, 0.5):
            for key, ok, fr in zip(rec_cells[s], d2 <= t2, front):
                if ok or fr:
                    acc_cells[key][0] += ok
                    acc_cells[key][1] += 1
        acc = np.mean([a / b for a, b in acc_cells.values()]) if acc_cells else 0.0
        out.append((acc, comp, 2 * acc * comp / (acc + comp) if acc + comp > 0 else 0.0))
    return np.array(out)


def run_eval(rec, gt, tmp_path, name="rec", extra=(), double=False):
    path = tmp_path / f"{name}.ply"
    if double:
        v = np.empty(len(rec), [("x", "<f8"), ("y", "<f8"), ("z", "<f8")])
        v["x"], v["y"], v["z"] = rec.T
        PlyData([PlyElement.describe(v, "vertex")]).write(str(path))
    else:
        io.write_ply(path, rec)
    out = tmp_path / f"{name}_rep"
    r = CliRunner().invoke(cli, ["-q", "eval", str(path), "--eth3d", str(gt), "-o", str(out), *extra])
    assert r.exit_code == 0, r.output
    res = json.loads((out / "report.json").read_text())["results"][0]
    s = res["scores"]
    return np.c_[s["accuracy"], s["completeness"], s["f1"]], res, out


OPTS = ["--no-clouds", "--no-plots"]


def test_exact_copy_scores_one(scene, tmp_path):
    s1, T1 = scene["scans"][0]
    got, res, out = run_eval(glob(s1, T1), scene["scene"], tmp_path)
    np.testing.assert_allclose(got, 1.0, atol=1e-12)
    files = set(res["files"])
    assert {"accuracy.tolerance_0.02.ply", "completeness.tolerance_0.02.ply", "eth3d_f1.png"} <= files
    vis = io.read_ply(out / "accuracy.tolerance_0.01.ply")
    assert (vis["rgb"] == [0, 255, 0]).all()  # every point accurate: green


def test_moved_toward_scanner_is_inaccurate_below_3cm(scene, tmp_path):
    s1, T1 = scene["scans"][0]
    rec = glob(along_ray(s1, -0.03), T1)
    got, _, _ = run_eval(rec, scene["scene"], tmp_path, extra=OPTS)
    want = np.array([0, 0, 1, 1, 1, 1.0])
    np.testing.assert_allclose(got[:, 0], want, atol=1e-12)  # accuracy
    np.testing.assert_allclose(got[:, 1], want, atol=1e-12)  # completeness
    np.testing.assert_allclose(got, eth3d_reference(rec, scene["scans"][:1], TOLS), atol=1e-6)


def test_points_behind_surface_are_unobserved(scene, tmp_path):
    s1, T1 = scene["scans"][0]
    back = s1[:, 1] < 0
    rec = glob(np.concatenate([s1[~back], along_ray(s1[back], 0.03)]), T1)
    got, _, _ = run_eval(rec, scene["scene"], tmp_path, extra=OPTS)
    np.testing.assert_allclose(got[:, 0], 1.0, atol=1e-12)  # occluded points do not hurt accuracy
    assert got[0, 1] < 0.6 and got[1, 1] < 0.6 and np.allclose(got[2:, 1], 1.0)
    np.testing.assert_allclose(got, eth3d_reference(rec, scene["scans"][:1], TOLS), atol=1e-6)


def test_free_space_outliers_cost_accuracy_behind_scanner_costs_nothing(scene, tmp_path):
    s1, T1 = scene["scans"][0]
    rng = np.random.default_rng(0)
    pick = s1[rng.choice(len(s1), 2000, replace=False)]
    free = pick / np.linalg.norm(pick, axis=1, keepdims=True) * 1.5  # on laser rays, 1.5 m from the scanner
    got, _, _ = run_eval(glob(np.concatenate([s1, free]), T1), scene["scene"], tmp_path, "d", OPTS)
    assert np.allclose(got[:, 1], 1.0) and np.ptp(got[:, 0]) < 1e-12 and 0.5 < got[0, 0] < 0.95
    behind = -pick * 0.5  # behind the scanner: no ray goes there
    got, _, _ = run_eval(glob(np.concatenate([s1, behind]), T1), scene["scene"], tmp_path, "e", OPTS)
    np.testing.assert_allclose(got, 1.0, atol=1e-12)


def test_density_does_not_matter_and_missing_wall_lowers_completeness_only(scene, tmp_path):
    s1, T1 = scene["scans"][0]
    n = int(round(np.sqrt(len(s1))))
    i, j = np.meshgrid(np.arange(n), np.arange(n))
    sub = s1[((i + j) % 2 == 0).ravel()]  # half the points, in a checkerboard (gaps of 8 mm < 1 cm)
    got, _, _ = run_eval(glob(sub, T1), scene["scene"], tmp_path, "f", OPTS)
    np.testing.assert_allclose(got, 1.0, atol=1e-12)
    got, _, _ = run_eval(glob(s1, T1), scene["two"], tmp_path, "g", OPTS)  # scan2's wall missing
    np.testing.assert_allclose(got[:, 0], 1.0, atol=1e-12)
    assert np.ptp(got[:, 1]) < 1e-12 and 0.5 < got[0, 1] < 0.85


def test_noisy_mixture_matches_brute_force(scene, tmp_path):
    rng = np.random.default_rng(5)
    parts = []
    for q, T in scene["scans"]:
        q = q[rng.random(len(q)) < 0.5]
        noisy = along_ray(q, rng.normal(0, 0.015, len(q))) + rng.normal(0, 0.0003, q.shape)
        parts.append(glob(noisy, T))
    box = rng.uniform([0, -2, -0.5], [5, 3, 1.5], (3000, 3))
    rec = np.concatenate(parts + [box])
    got, res, _ = run_eval(rec, scene["two"], tmp_path, "h", OPTS, double=True)
    ref = eth3d_reference(rec, scene["scans"], TOLS)
    np.testing.assert_allclose(got, ref, atol=1e-6)
    assert 0.3 < got[0, 0] < 0.95 and got[-1, 0] > got[0, 0]  # a real mixture: not all 0 or 1
    assert any("double" in n for n in res["notes"])  # read correctly, and the official pitfall is flagged


def test_coloured_clouds_show_each_points_class(scene, tmp_path):
    """The error-coloured PLYs (written from one shared record buffer per cloud) hold the input
    points in input order, green / red / blue exactly where evaluate() finds them accurate / in
    front of a measured point / unobserved, and the GT complete (green) or not (red)."""
    from pipelines.evaluate import eth3d

    s1, T1 = scene["scans"][0]
    rng = np.random.default_rng(2)
    pick = s1[rng.choice(len(s1), 1500, replace=False)]
    rec = glob(np.concatenate([along_ray(s1[::2], rng.normal(0, 0.01, len(s1[::2]))),
                               pick / np.linalg.norm(pick, axis=1, keepdims=True) * 1.5, -pick * 0.5]), T1)
    _, res, out = run_eval(rec, scene["scene"], tmp_path, "vis", ["--no-plots"])
    want = eth3d.evaluate(rec, scene["scans"][:1], TOLS)
    green, red, blue = [0, 255, 0], [255, 0, 0], [0, 0, 255]
    for t, t2 in zip(TOLS, want["tolerances_squared"]):
        acc = io.read_ply(out / f"accuracy.tolerance_{t:g}.ply")
        np.testing.assert_array_equal(acc["xyz"], rec.astype(np.float32))
        ok, fr = want["d2_rec"] <= t2, want["front"]
        expect = np.where(ok[:, None], green, np.where(fr[:, None], red, blue))
        np.testing.assert_array_equal(acc["rgb"], expect)
        comp = io.read_ply(out / f"completeness.tolerance_{t:g}.ply")
        np.testing.assert_array_equal(comp["xyz"], want["gt"])
        np.testing.assert_array_equal(comp["rgb"], np.where((want["d2_gt"] <= t2)[:, None], green, red))
    first = io.read_ply(out / "accuracy.tolerance_0.01.ply")["rgb"]
    assert all((first == c).all(1).sum() > 500 for c in (green, red, blue))  # all three classes occur


def test_fast_ply_reader_reads_what_plyfile_reads(tmp_path):
    """points.read_xyz (one np.fromfile for plain binary vertex lists) returns plyfile's numbers, in
    the stored float type, for little / big endian, float / double, extra properties and faces;
    other files (ascii, truncated) go through io.read_ply and its one-line errors."""
    from pipelines.errors import GomvsError
    from pipelines.evaluate.points import read_xyz

    rng = np.random.default_rng(0)
    xyz = rng.normal(0, 3, (1000, 3))
    faces = np.array([(np.array([0, 1, 2]),), (np.array([3, 4, 5]),)], [("vertex_indices", "i4", (3,))])
    for k, (typ, order, extra, text) in enumerate([("f4", "<", False, False), ("f8", "<", True, False),
                                                    ("f4", ">", True, False), ("f4", "<", False, True)]):
        fields = [("x", typ), ("y", typ), ("z", typ)] + ([("red", "u1"), ("quality", "f8")] if extra else [])
        v = np.zeros(len(xyz), fields)
        v["x"], v["y"], v["z"] = xyz.T
        elements = ([PlyElement.describe(v, "vertex")]
                    + ([PlyElement.describe(faces, "face")] if extra else []))
        path = tmp_path / f"c{k}.ply"
        PlyData(elements, text=text, byte_order=order).write(str(path))
        got = read_xyz(path)
        assert got.dtype == (np.float32 if typ == "f4" and not text else np.float64)  # ascii: through plyfile
        np.testing.assert_array_equal(got, np.stack([v["x"], v["y"], v["z"]], 1))
    path = tmp_path / "c0.ply"
    cut = tmp_path / "cut.ply"
    cut.write_bytes(path.read_bytes()[:-100])
    with pytest.raises(GomvsError, match="cut.ply"):
        read_xyz(cut)


def test_bad_ground_truth_is_one_line(scene, tmp_path):
    s1, T1 = scene["scans"][0]
    io.write_ply(tmp_path / "r.ply", glob(s1, T1))
    r = CliRunner().invoke(cli, ["eval", str(tmp_path / "r.ply"), "--eth3d", str(tmp_path)])
    assert r.exit_code == 1 and "scan_alignment.mlp" in r.output and len(r.output.strip().splitlines()) == 1
    _mlp(tmp_path / "bad.mlp", ["missing.ply"], [np.eye(4)])
    r = CliRunner().invoke(cli, ["eval", str(tmp_path / "r.ply"), "--eth3d", str(tmp_path / "bad.mlp")])
    assert r.exit_code == 1 and "missing.ply" in r.output and "Traceback" not in r.output


# ------------------------------------------------------------------------------ float32 rules
def _room_scan(t, R=np.eye(3), step=0.01):
    """The corner of a 4 x 3 m room seen from a scanner at t: floor z = 0, walls x = 4.00 and
    y = 3.00, every GT point on voxel planes (coordinates are multiples of 1 cm; the corner only,
    0.6 x 0.6 x 0.3 m, to keep the brute force small). Returns scanner-frame float32 points, as a scan
    PLY stores them, and global_T_mesh."""
    xs, ys, zs = np.arange(3.4, 4.0, step), np.arange(2.4, 3.0, step), np.arange(step, 0.3, step)
    floor = np.stack(np.meshgrid(xs, ys, [0.0]), -1).reshape(-1, 3)
    wall_x = np.stack(np.meshgrid([4.0], ys, zs), -1).reshape(-1, 3)
    wall_y = np.stack(np.meshgrid(xs, [3.0], zs), -1).reshape(-1, 3)
    g = np.round(np.concatenate([floor, wall_x, wall_y]), 2)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return ((g - t) @ R).astype(np.float32), T  # R^T (g - t)


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    root = tmp_path_factory.mktemp("eth3d_room")
    rot90 = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    scans = [_room_scan(np.array([3.67, 2.71, 1.2])), _room_scan(np.array([3.53, 2.57, 1.2]), rot90)]
    for k, (q, _) in enumerate(scans):
        io.write_ply(root / f"scan{k + 1}.ply", q)
    _mlp(root / "scan_alignment.mlp", ["scan1.ply", "scan2.ply"], [T for _, T in scans])
    return root, scans


def test_cells_and_transforms_follow_the_official_float32_rules(room):
    from pipelines.evaluate import eth3d, points

    root, scans = room
    entries = eth3d.parse_mlp(root / "scan_alignment.mlp")
    assert all(T.dtype == np.float32 for _, T in entries)  # Eigen::Matrix4f
    res = eth3d.evaluate(np.zeros((0, 3)), [(io.read_ply(p)["xyz"], T) for p, T in entries], TOLS)
    want = np.concatenate([pcl_transform(q, T) for q, T in scans])
    by_row = lambda a: a[np.lexsort(a.T[::-1])]  # noqa: E731 (gomvs reorders the points)
    assert np.array_equal(by_row(res["gt"]), by_row(want))  # bit for bit
    # a transform in float64 rounded once differs on some points (so the check above has teeth)
    g64 = np.concatenate([q.astype(float) @ T[:3, :3].T + T[:3, 3] for q, T in scans]).astype(np.float32)
    assert (g64 != want).any(axis=1).sum() > 100
    # the cell: floor(p * float(1/voxel) + shift) in float32, not p / voxel
    for shift in (0.0, 0.5):
        official = official_cell(want, 0.01, shift)
        assert np.array_equal(points.cell_coords(want, 0.01, shift), official)
    divided = np.floor(want / np.float32(0.01)).astype(int)
    assert (divided != official_cell(want, 0.01, 0.0)).any(axis=1).sum() > 100


def test_axis_aligned_ground_truth_matches_the_official_rules(room, tmp_path):
    """The issue's case: surfaces exactly on voxel planes, where float64 cells gave completeness
    0.2153 / 0.6370 / ... against the official 0.1986 / 0.6180 / ... ."""
    root, scans = room
    rng = np.random.default_rng(3)
    gt = np.concatenate([pcl_transform(q, T) for q, T in scans]).astype(float)
    part = gt[rng.random(len(gt)) < 0.35]
    rec = np.concatenate([part + rng.normal(0, 0.012, part.shape),
                          rng.uniform([3.4, 2.4, 0], [4, 3, 0.3], (300, 3))])
    got, _, _ = run_eval(rec, root / "scan_alignment.mlp", tmp_path, "room", OPTS)
    ref = eth3d_reference(rec, scans, TOLS)
    np.testing.assert_allclose(got, ref, atol=1e-6)
    assert 0.3 < got[0, 1] < 0.9 and 0.2 < got[0, 0] < 0.95  # partial at 1 cm: neither 0 nor 1

    # the same scene scored with float64 transforms and divided cells moves completeness visibly
    from collections import Counter
    g64 = np.concatenate([q.astype(float) @ T[:3, :3].T + T[:3, 3] for q, T in scans]).astype(np.float32)
    near = np.concatenate([_sqdist(g, rec).min(1) for g in np.array_split(g64.astype(float), 40)])
    comp64 = []
    for t in TOLS[:2]:
        cells = Counter()
        done = Counter()
        for s in (0.0, 0.5):
            for c, ok in zip(map(tuple, np.floor(g64 / np.float32(0.01) + np.float32(s)).astype(int)),
                             near <= t * t):
                cells[(s, *c)] += 1
                done[(s, *c)] += ok
        comp64.append(np.mean([done[k] / cells[k] for k in cells]))
    assert max(abs(c - g) for c, g in zip(comp64, got[:2, 1])) > 1e-4  # 100x the tolerance above


def test_mlp_numbers_are_read_straight_to_float32():
    from decimal import Decimal

    from pipelines.evaluate.eth3d import parse_float32

    lo = np.float32(1.0)
    hi = np.nextafter(lo, np.float32(2))
    mid = (Decimal(float(lo)) + Decimal(float(hi))) / 2
    text = str(mid + Decimal("1e-20"))  # just above a float32 midpoint, below double resolution
    assert np.float32(float(text)) == lo  # through a double: rounds twice, to the even neighbour
    assert parse_float32(text) == hi  # straight to float, as std::istream >> float
    assert parse_float32("0.1") == np.float32(0.1) and parse_float32("-1.2") == np.float32(-1.2)


def test_grid_and_tree_candidates_agree(scene, monkeypatch):
    """The beam test's three candidate searches (the official grid cells, as numpy candidate arrays;
    a KD-tree over ray directions for boxes spanning many cells; the C loop over the packed scan
    grid, which also does the transform to the scan frame) give the same flags on points of every
    kind."""
    from pipelines.evaluate import eth3d, eth3d_float, native

    rng = np.random.default_rng(11)
    (s1, T1), _ = scene["scans"]
    q = s1[rng.random(len(s1)) < 0.3]
    pts = np.concatenate([along_ray(q, rng.normal(0, 0.01, len(q))), rng.uniform(-3, 3, (3000, 3)),
                          rng.normal(0, 0.05, (200, 3))])  # surface, clutter, right at the scanner
    pts = glob(pts, T1).astype(np.float32)  # global frame, as evaluate() gets them
    prep = eth3d.prepare_scan(s1)
    tan = eth3d_float.tan_divergence(0.011)
    monkeypatch.setenv("GOMVS_NATIVE", "0")
    native.reset()
    p_s = eth3d_float.global_to_scan(pts, T1)
    grid = eth3d._beam_hits(p_s, prep, 0.001125, tan, big_box=10**9)
    tree = eth3d._beam_hits(p_s, prep, 0.001125, tan, big_box=0)
    assert np.isfinite(grid[0]).sum() > 1000 and grid[1].sum() > 100
    np.testing.assert_array_equal(grid[0], tree[0])
    np.testing.assert_array_equal(grid[1], tree[1])
    assert not eth3d._classify_native(pts, s1, T1, 0.001125, tan, grid[0].copy(), grid[1].copy())
    monkeypatch.setenv("GOMVS_NATIVE", "1")
    native.reset()
    if native.scan_lib() is not None:
        d2, front = np.full(len(pts), np.inf, np.float32), np.zeros(len(pts), bool)
        assert eth3d._classify_native(pts, s1, T1, 0.001125, tan, d2, front)
        np.testing.assert_array_equal(d2, grid[0])
        np.testing.assert_array_equal(front, grid[1])
    native.reset()


def test_cell_ids_equal_numpys_unique(monkeypatch):
    """The C hash pass behind cell_ids gives np.unique's sorted inverse, on a cloud with negative,
    far and duplicate points."""
    from pipelines.evaluate import native
    from pipelines.evaluate.points import cell_ids

    rng = np.random.default_rng(4)
    pts = np.concatenate([rng.normal(0, 2, (50000, 3)), rng.uniform(-500, 500, (300, 3))]).astype(np.float32)
    pts = np.concatenate([pts, pts[:1000]])
    out = {}
    for flag in ("0", "1"):
        monkeypatch.setenv("GOMVS_NATIVE", flag)
        native.reset()
        out[flag] = [cell_ids(pts, 0.01, s) for s in (0.0, 0.5)]
    native.reset()
    for a, b in zip(out["0"], out["1"]):
        np.testing.assert_array_equal(a, b)
    assert out["0"][0].max() > 10000


def test_radix_sort_and_spatial_order(monkeypatch):
    """The C radix argsort is numpy's stable argsort (ties in input order, keys of 3 to 62 bits);
    spatial_order, on both paths, groups points by cubes in row-major cube order."""
    from pipelines.evaluate import native
    from pipelines.evaluate.points import spatial_order

    rng = np.random.default_rng(9)
    if native.lib() is not None:
        for top in (8, 1 << 20, 1 << 62):
            keys = rng.integers(0, top, 20000)
            np.testing.assert_array_equal(native.radix_argsort(keys), np.argsort(keys, kind="stable"))
    pts = np.concatenate([rng.normal(0, 1, (20000, 3)), rng.uniform(-50, 50, (100, 3))]).astype(np.float32)
    for flag in ("0", "1"):
        monkeypatch.setenv("GOMVS_NATIVE", flag)
        native.reset()
        order = spatial_order(pts, 0.25)
        assert np.array_equal(np.sort(order), np.arange(len(pts)))
        c = np.floor((pts[order].astype(float) - pts.min(0)) / 0.25).astype(np.int64)
        key = (c[:, 0] * (c[:, 1].max() + 1) + c[:, 1]) * (c[:, 2].max() + 1) + c[:, 2]
        assert (np.diff(key) >= 0).mean() > 0.999  # a cube boundary may round either way in float32
    native.reset()


def test_nearest_distances_grid_equals_brute_force(monkeypatch):
    """Completeness's nearest distances: the C cube grid (with a KD-tree for GT points in holes)
    and the KD-tree path both give the brute-force smallest float ((dx^2 + dy^2) + dz^2), on a
    cloud with dense and sparse parts, a hole, far points and GT points beyond the radius."""
    from pipelines.evaluate import eth3d, native

    rng = np.random.default_rng(12)
    gt = np.concatenate([rng.uniform([0, 0, 0], [1, 1, 0.01], (3000, 3)), rng.uniform(-1, 2, (300, 3)),
                         [[10, 10, 10]]]).astype(np.float32)
    dense = rng.uniform([0, 0, 0.002], [0.2, 0.2, 0.003], (12000, 3))  # ~30 points per 1 cm cube
    sparse = rng.uniform([0.4, 0, -0.05], [1, 1, 0.05], (3000, 3))  # x in (0.2, 0.4): a hole
    far = rng.uniform(-20, 20, (300, 3))
    radius = 0.5 * (1 + 1e-5)
    # mixed; dense only (the grid makes its cubes finer); sparse only (coarser)
    for rec in (np.concatenate([dense, sparse, far]), dense, np.concatenate([sparse[::3], far])):
        rec = rec.astype(np.float32)
        want = np.empty(len(gt), np.float32)
        for a in range(0, len(gt), 250):
            dv = gt[a:a + 250, None, :] - rec[None]
            want[a:a + 250] = ((dv[..., 0] * dv[..., 0] + dv[..., 1] * dv[..., 1])
                               + dv[..., 2] * dv[..., 2]).min(1)
        within = want <= np.float32(0.5) ** 2
        assert within.sum() > 1000 and (~within).sum() > 50
        for flag in ("0", "1"):
            monkeypatch.setenv("GOMVS_NATIVE", flag)
            native.reset()
            got = eth3d.nearest_d2(rec, gt, radius)
            np.testing.assert_array_equal(got[within], want[within])
            assert (got[~within] > np.float32(0.5) ** 2).all()
    native.reset()


def test_accuracy_sweep_c_equals_numpy(monkeypatch):
    """The C tolerance sweep and the numpy one give the same accuracies (cells of 1-40 points,
    points never accurate, in front only, accurate from the first tolerance)."""
    from pipelines.evaluate import eth3d, native

    rng = np.random.default_rng(8)
    n = 30000
    d2 = np.where(rng.random(n) < 0.3, np.inf, rng.random(n) ** 4 * 0.3).astype(np.float32)
    front = rng.random(n) < 0.2
    ids = [np.unique(rng.integers(0, m, n), return_inverse=True)[1] for m in (8000, 700)]
    t2 = np.unique(np.float32(np.geomspace(0.002, 0.5, 46)) ** 2)
    out = {}
    for flag in ("0", "1"):
        monkeypatch.setenv("GOMVS_NATIVE", flag)
        native.reset()
        out[flag] = eth3d.accuracy_sweep(d2, front, ids, t2)
    native.reset()
    assert 0.1 < out["0"][0] < out["0"][-1] < 1
    np.testing.assert_array_equal(np.float32(out["0"]), np.float32(out["1"]))
