"""`gomvs eval --tnt`: Tanks and Temples precision / recall / F on a synthetic scene in T&T's formats.

The reference restates EvaluateHisto independently in numpy: polygon crop (even-odd rule + z range),
open3d's voxel averaging (cells from min_bound - voxel/2), KD-tree distances, strict "< tau".
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner
from scipy.spatial import cKDTree

from gomvs_cli.main import cli
from pipelines import io

TAU = 0.01  # "Barn"
POLY = np.array([[-0.6, -0.55], [0.62, -0.5], [0.7, 0.3], [0.05, 0.66], [-0.58, 0.45]])
ZMIN, ZMAX = -0.05, 0.6


def similarity(scale, deg, t):
    a = np.deg2rad(deg)
    T = np.eye(4)
    T[:3, :3] = scale * np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    T[:3, 3] = t
    return T


def apply(T, p):
    return p @ T[:3, :3].T + T[:3, 3]


def box_scene(rng, n):
    """A 0.4 x 0.3 x 0.5 m box on a 1.6 m floor: points uniform over the visible area."""
    faces = [(0.4 * 0.3, lambda u, v: np.c_[u * 0.4 - 0.2, v * 0.3 - 0.15, np.full(len(u), 0.5)]),
             (0.4 * 0.5, lambda u, v: np.c_[u * 0.4 - 0.2, np.full(len(u), -0.15), v * 0.5]),
             (0.4 * 0.5, lambda u, v: np.c_[u * 0.4 - 0.2, np.full(len(u), 0.15), v * 0.5]),
             (0.3 * 0.5, lambda u, v: np.c_[np.full(len(u), -0.2), u * 0.3 - 0.15, v * 0.5]),
             (0.3 * 0.5, lambda u, v: np.c_[np.full(len(u), 0.2), u * 0.3 - 0.15, v * 0.5]),
             (1.6 * 1.6, lambda u, v: np.c_[u * 1.6 - 0.8, v * 1.6 - 0.8, np.zeros(len(u))])]
    total = sum(a for a, _ in faces)
    out = []
    for k, (area, f) in enumerate(faces):
        m = int(n * area / total)
        p = f(rng.random(m), rng.random(m))
        if k == 5:
            p = p[~((np.abs(p[:, 0]) < 0.2) & (np.abs(p[:, 1]) < 0.15))]  # no floor under the box
        out.append(p)
    return out


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("tnt")
    d = root / "Barn"
    d.mkdir()
    rng = np.random.default_rng(0)
    gt = np.concatenate(box_scene(rng, 120_000))
    io.write_ply(d / "Barn.ply", gt)
    crop = {"class_name": "SelectionPolygonVolume", "orthogonal_axis": "Z", "axis_min": ZMIN,
            "axis_max": ZMAX,
            "bounding_polygon": [[x, y, 0.0] for x, y in POLY], "version_major": 1, "version_minor": 0}
    (d / "Barn.json").write_text(json.dumps(crop))
    S = similarity(0.8, 40, [0.3, -0.2, 0.1])  # GT -> reference COLMAP frame; trans is its inverse
    trans = np.linalg.inv(S)
    np.savetxt(d / "Barn_trans.txt", trans)
    # reconstruction (made in the COLMAP frame): noise, a hole in one face, in-crop outliers, junk outside
    parts = box_scene(np.random.default_rng(1), 100_000)
    parts[1] = parts[1][~((np.abs(parts[1][:, 0]) < 0.1) & (np.abs(parts[1][:, 2] - 0.25) < 0.15))]
    rec = np.concatenate(parts)
    rec += np.random.default_rng(2).normal(0, 0.004, rec.shape)
    rec = np.concatenate([rec, rng.uniform([-0.5, -0.4, 0], [0.5, 0.4, 0.55], (2000, 3)),
                          rng.uniform([2, 2, 0], [3, 3, 1], (5000, 3))])
    io.write_ply(root / "tmp.ply", rec)
    gt_frame_rec = io.read_ply(root / "tmp.ply")["xyz"]  # as stored (float32)
    io.write_ply(root / "rec.ply", apply(S, gt_frame_rec))
    # trajectories: 30 cameras on a ring (camera-to-world), reference in the COLMAP frame
    ang = np.linspace(0, 2 * np.pi, 30, endpoint=False)
    centres = np.c_[1.2 * np.cos(ang), 1.2 * np.sin(ang), 0.5 + 0.1 * np.sin(3 * ang)]

    def write_log(path, T):
        lines = []
        for i, c in enumerate(centres):
            P = np.eye(4)
            P[:3, 3] = apply(T, c[None])[0]
            lines += [f"{i} {i} 0"] + [" ".join(f"{v:.12f}" for v in row) for row in P]
        path.write_text("\n".join(lines) + "\n")

    write_log(d / "Barn_COLMAP_SfM.log", S)
    Q = similarity(1.3, -75, [2.0, 1.0, -0.5])  # the user's own frame
    write_log(root / "own.log", Q @ S)
    io.write_ply(root / "own.ply", apply(Q @ S, gt_frame_rec))
    return {"root": root, "scene": d, "gt": io.read_ply(d / "Barn.ply")["xyz"],
            "rec_gt_frame": io.read_ply(root / "rec.ply")["xyz"] @ trans[:3, :3].T + trans[:3, 3]}


# ------------------------------------------------------------------------------ reference
def _in_poly(xy):
    inside = np.zeros(len(xy), bool)
    x, y = xy[:, 0], xy[:, 1]
    for (x1, y1), (x2, y2) in zip(POLY, np.roll(POLY, -1, 0)):
        cross = (y1 > y) != (y2 > y)
        with np.errstate(divide="ignore", invalid="ignore"):
            xint = x1 + (y - y1) * (x2 - x1) / (y2 - y1)
        inside ^= cross & (x < xint)
    return inside


def _crop_voxel(p, voxel):
    p = p[_in_poly(p[:, :2]) & (p[:, 2] >= ZMIN) & (p[:, 2] <= ZMAX)]
    lo = p.min(0) - voxel / 2
    key = np.floor((p - lo) / voxel).astype(np.int64)
    _, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    inv = inv.ravel()
    return np.stack([np.bincount(inv, p[:, k]) for k in range(3)], 1) / cnt[:, None]


def tnt_reference(rec_gt_frame, gt, tau):
    s, t = _crop_voxel(rec_gt_frame, tau / 2), _crop_voxel(gt, tau / 2)
    d1, d2 = cKDTree(t).query(s)[0], cKDTree(s).query(t)[0]
    p, r = (d1 < tau).mean(), (d2 < tau).mean()
    return p, r, 2 * p * r / (p + r)


def run_eval(cloud, scene_dir, out, *extra):
    r = CliRunner().invoke(cli, ["-q", "eval", str(cloud), "--tnt", str(scene_dir), "-o", str(out), *extra])
    assert r.exit_code == 0, r.output
    return json.loads((out / "report.json").read_text())["results"][0]


def test_given_alignment_matches_reference(scene, tmp_path):
    res = run_eval(scene["root"] / "rec.ply", scene["scene"], tmp_path / "a")
    s = res["scores"]
    p, r, f = tnt_reference(scene["rec_gt_frame"], scene["gt"], TAU)
    assert abs(s["precision"] - p) < 1e-6 and abs(s["recall"] - r) < 1e-6 and abs(s["fscore"] - f) < 1e-6
    assert 0.5 < s["recall"] < 0.99 and 0.5 < s["precision"] < 0.995  # the hole and the outliers count
    assert s["tau"] == TAU and {"Barn.precision.ply", "Barn.recall.ply"} <= set(res["files"])
    assert any(f.startswith("PR_Barn_@d_th_0_0100") for f in res["files"])


def test_trajectory_registration_and_icp(scene, tmp_path):
    base = run_eval(scene["root"] / "rec.ply", scene["scene"], tmp_path / "a", "--no-clouds",
                    "--no-plots")["scores"]
    own = run_eval(scene["root"] / "own.ply", scene["scene"], tmp_path / "b", "--tnt-frame",
                   str(scene["root"] / "own.log"), "--no-clouds", "--no-plots")["scores"]
    assert abs(own["fscore"] - base["fscore"]) < 2e-3
    # start ~1.7 cm off (in the GT frame): ICP brings the score back
    off = io.read_ply(scene["root"] / "rec.ply")["xyz"] + [0.01, -0.008, 0.004]
    io.write_ply(tmp_path / "off.ply", off)
    raw = run_eval(tmp_path / "off.ply", scene["scene"], tmp_path / "c", "--no-clouds",
                   "--no-plots")["scores"]
    icp = run_eval(tmp_path / "off.ply", scene["scene"], tmp_path / "d", "--tnt-icp", "--no-clouds",
                   "--no-plots")["scores"]
    assert icp["fscore"] > raw["fscore"] + 0.02 and abs(icp["fscore"] - base["fscore"]) < 0.02


def test_bad_input(scene, tmp_path):
    r = CliRunner().invoke(cli, ["eval", str(scene["root"] / "rec.ply"), "--tnt", str(tmp_path / "Truck")])
    assert r.exit_code == 1 and "Truck.ply" in r.output and len(r.output.strip().splitlines()) == 1
    r = CliRunner().invoke(cli, ["eval", str(scene["root"] / "rec.ply"), "--tnt", str(scene["scene"]),
                                 "--tnt-frame", str(tmp_path / "none.log")])
    assert r.exit_code == 1 and "none.log" in r.output
