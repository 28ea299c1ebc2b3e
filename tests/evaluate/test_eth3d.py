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
                   + "".join(" ".join(f"{v:.17g}" for v in r) + " \n" for r in T) + "</MLMatrix44>\n  </MLMesh>\n"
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
    _mlp(root / "two_scans.mlp", ["courtyard/dslr_scan_eval/scan1.ply", "courtyard/dslr_scan_eval/scan2.ply"], [T1, T2])
    return {"root": root, "scene": root / "courtyard", "two": root / "two_scans.mlp", "scans": [(s1, T1), (s2, T2)]}


def glob(q, T):
    return q @ T[:3, :3].T + T[:3, 3]


def along_ray(q, delta):
    """Scanner-frame points moved by delta along their own laser ray (negative: toward the scanner)."""
    r = np.linalg.norm(q, axis=1, keepdims=True)
    return q / r * (r + np.reshape(delta, (-1, 1)))


# ------------------------------------------------------------------------------ brute-force reference
def _sqdist(a, b):
    return np.maximum((a**2).sum(1)[:, None] + (b**2).sum(1)[None] - 2 * a @ b.T, 0)


def eth3d_reference(rec, scans, tols, voxel=0.01, r0=0.001125, div=0.011):
    rec = rec.astype(np.float32).astype(np.float64)
    gt = np.concatenate([glob(q, T) for q, T in scans]).astype(np.float32).astype(np.float64)
    d2_gt = np.concatenate([_sqdist(g, rec).min(1) for g in np.array_split(gt, len(gt) // 512 + 1)])
    d2 = np.full(len(rec), np.inf)
    front = np.zeros(len(rec), bool)
    for q, T in scans:
        q = q[np.linalg.norm(q, axis=1) > 0]
        qn = np.linalg.norm(q, axis=1)
        qh = q / qn[:, None]
        ps = (T[:3, :3].T @ (rec - T[:3, 3]).T).T
        for a in range(0, len(ps), 256):
            p = ps[a:a + 256]
            dot = p @ qh.T
            perp2 = (p**2).sum(1)[:, None] - dot**2
            beam = r0 + np.linalg.norm(p, axis=1) * np.tan(np.deg2rad(div))
            rel = (dot >= 0) & (perp2 <= beam[:, None] ** 2)
            dist2 = _sqdist(p, q)
            d2[a:a + 256] = np.minimum(d2[a:a + 256], np.where(rel, dist2, np.inf).min(1))
            front[a:a + 256] |= (rel & (dot < qn[None])).any(1)

    def cells(pts, shift):
        c = np.floor(pts.astype(np.float32) / np.float32(voxel) + np.float32(shift)).astype(int)
        return [(shift, *x) for x in map(tuple, c)]

    out = []
    gt_cells = {s: cells(gt, s) for s in (0.0, 0.5)}
    rec_cells = {s: cells(rec, s) for s in (0.0, 0.5)}
    for t in tols:
        comp_cells = defaultdict(lambda: [0, 0])
        for s in (0.0, 0.5):
            for key, ok in zip(gt_cells[s], d2_gt <= t * t):
                comp_cells[key][0] += ok
                comp_cells[key][1] += 1
        comp = np.mean([a / b for a, b in comp_cells.values()])
        acc_cells = defaultdict(lambda: [0, 0])
        for s in (0.0, 0.5):
            for key, ok, fr in zip(rec_cells[s], d2 <= t * t, front):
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
    np.testing.assert_allclose(got, eth3d_reference(rec, scene["scans"][:1], TOLS), atol=1e-4)


def test_points_behind_surface_are_unobserved(scene, tmp_path):
    s1, T1 = scene["scans"][0]
    back = s1[:, 1] < 0
    rec = glob(np.concatenate([s1[~back], along_ray(s1[back], 0.03)]), T1)
    got, _, _ = run_eval(rec, scene["scene"], tmp_path, extra=OPTS)
    np.testing.assert_allclose(got[:, 0], 1.0, atol=1e-12)  # occluded points do not hurt accuracy
    assert got[0, 1] < 0.6 and got[1, 1] < 0.6 and np.allclose(got[2:, 1], 1.0)
    np.testing.assert_allclose(got, eth3d_reference(rec, scene["scans"][:1], TOLS), atol=1e-4)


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
    np.testing.assert_allclose(got, ref, atol=1e-4)
    assert 0.3 < got[0, 0] < 0.95 and got[-1, 0] > got[0, 0]  # a real mixture: not all 0 or 1
    assert any("double" in n for n in res["notes"])  # read correctly, and the official pitfall is flagged


def test_bad_ground_truth_is_one_line(scene, tmp_path):
    s1, T1 = scene["scans"][0]
    io.write_ply(tmp_path / "r.ply", glob(s1, T1))
    r = CliRunner().invoke(cli, ["eval", str(tmp_path / "r.ply"), "--eth3d", str(tmp_path)])
    assert r.exit_code == 1 and "scan_alignment.mlp" in r.output and len(r.output.strip().splitlines()) == 1
    _mlp(tmp_path / "bad.mlp", ["missing.ply"], [np.eye(4)])
    r = CliRunner().invoke(cli, ["eval", str(tmp_path / "r.ply"), "--eth3d", str(tmp_path / "bad.mlp")])
    assert r.exit_code == 1 and "missing.ply" in r.output and "Traceback" not in r.output
