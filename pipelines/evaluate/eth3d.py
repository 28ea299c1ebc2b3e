"""ETH3D multi-view: ETH3DMultiViewEvaluation's algorithm (reference/evaluation.md, section 2.3).

- GT = laser scans listed in the first <MeshGroup> of the .mlp; each scan PLY is in its scanner's
  frame (scanner at the origin), <MLMatrix44> (row-major) is global_T_mesh.
- Completeness(t): a GT point is complete if its nearest reconstruction point is within t.
- Accuracy(t), per reconstruction point p and scan s: p_s = R^T (p - t_s), beam = r0 + |p_s| tan(div).
  A scan point q is relevant if q^.p_s >= 0 and |p_s - (q^.p_s) q^|^2 <= beam^2 (p inside q's laser
  beam). p is accurate if a relevant q of any scan has |q - p_s| <= t, else inaccurate if a relevant q
  has q^.p_s < |q| (p in free space the laser crossed), else unobserved (ignored).
- Both are averaged per voxel cell: cells floor(p / voxel + shift) in float32 for shift 0 and 0.5,
  pooled. Completeness = sum of cell fractions / number of GT cells; accuracy = mean of accurate/valid
  over cells with valid (accurate + inaccurate) points. F1 = 2AC / (A + C).
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from .. import io, log
from ..errors import GomvsError
from .points import cell_ids, spatial_order

SHIFTS = (0.0, 0.5)
GREEN, RED, BLUE = (0, 255, 0), (255, 0, 0), (0, 0, 255)


# ------------------------------------------------------------------------------------------ input
def find_mlp(root: Path) -> Path:
    root = Path(root)
    if root.is_file():
        return root
    for cand in (root / "dslr_scan_eval" / "scan_alignment.mlp", root / "scan_alignment.mlp"):
        if cand.is_file():
            return cand
    raise GomvsError(f"ETH3D ground truth missing: expected {root / 'dslr_scan_eval' / 'scan_alignment.mlp'} "
                     "(the scene's dslr_scan_eval folder from the ETH3D download)")


def parse_mlp(path: Path) -> list[tuple[Path, np.ndarray]]:
    """[(scan ply, global_T_mesh 4x4)] of the first <MeshGroup>, as the official tool reads it."""
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as e:
        raise GomvsError(f"{path}: not a readable MeshLab project ({e})") from None
    group = root.find("MeshGroup") if root.tag != "MeshGroup" else root
    meshes = [] if group is None else group.findall("MLMesh")
    if not meshes:
        raise GomvsError(f"{path}: no <MeshGroup>/<MLMesh> entries; is this an ETH3D scan_alignment.mlp?")
    out = []
    for m in meshes:
        name = m.get("filename") or ""
        ply = Path(name) if name.startswith("/") else path.parent / name
        mat = m.find("MLMatrix44")
        try:
            T = np.array([float(x) for x in (mat.text or "").split()]).reshape(4, 4)
        except (AttributeError, ValueError):
            raise GomvsError(f"{path}: the matrix of {name} is not 16 numbers") from None
        if not np.allclose(T[3], [0, 0, 0, 1]):
            raise GomvsError(f"{path}: the matrix of {name} has last row {T[3].tolist()}, expected 0 0 0 1")
        if not ply.is_file():
            raise GomvsError(f"ETH3D scan missing: {path} lists {ply}, which does not exist")
        out.append((ply, T))
    return out


def double_coordinates(path: Path) -> bool:
    """True if the PLY header declares double x: the official tool then silently scores 0."""
    with open(path, "rb") as f:
        head = f.read(4096).split(b"end_header")[0].decode("latin-1").split("\n")
    return any(line.split()[:3] in (["property", "double", "x"], ["property", "float64", "x"]) for line in head)


# ------------------------------------------------------------------------------------------ scoring
def _beam_hits(p_s: np.ndarray, qdir: np.ndarray, qnorm: np.ndarray, qtree: cKDTree, q: np.ndarray,
               r0: float, tan_div: float, chunk: int = 250_000) -> tuple[np.ndarray, np.ndarray]:
    """For points p_s [N,3] in one scanner's frame: (min |q - p_s|^2 over relevant q, any relevant q
    with q^.p_s < |q|). Candidates: a KD-tree over the unit ray directions q^, searched with the
    chord matching the beam's half-angle at p's range, then the exact beam test."""
    n = len(p_s)
    d2min = np.full(n, np.inf)
    front = np.zeros(n, bool)
    r = np.linalg.norm(p_s, axis=1)
    ok = r > 1e-9  # a point on the scanner itself has no direction: unobserved
    beam = r0 + r * tan_div
    sin_t = np.minimum(1.0, beam / np.where(ok, r, 1.0))
    chord = 2 * np.sin(np.arcsin(sin_t) / 2) * (1 + 1e-6) + 1e-12
    pdir = p_s / np.where(ok, r, 1.0)[:, None]
    # group by search radius (powers of sqrt 2) so each group runs one fixed-radius pair search
    group = np.where(ok, np.floor(np.log2(chord) * 2), np.inf)
    for g in np.unique(group[ok]):
        idx = np.flatnonzero(group == g)
        rad = float(chord[idx].max())
        for a in range(0, len(idx), chunk):
            sub = idx[a:a + chunk]
            pairs = cKDTree(pdir[sub]).sparse_distance_matrix(qtree, rad, output_type="ndarray")
            i, j = sub[pairs["i"]], pairs["j"]
            del pairs
            dot = np.einsum("ij,ij->i", qdir[j], p_s[i])
            perp = p_s[i] - dot[:, None] * qdir[j]
            rel = (dot >= 0) & (np.einsum("ij,ij->i", perp, perp) <= beam[i] ** 2)
            i, j, dot = i[rel], j[rel], dot[rel]
            diff = q[j] - p_s[i]
            np.minimum.at(d2min, i, np.einsum("ij,ij->i", diff, diff))
            front[i[dot < qnorm[j]]] = True
    return d2min, front


def _cell_mean(ids: list[np.ndarray], num: np.ndarray, den: np.ndarray) -> tuple[float, int]:
    """Sum over cells (both grids) of num/den for cells with den > 0, and their count."""
    total, cells = 0.0, 0
    for c in ids:
        n_ = np.bincount(c, num)
        d_ = np.bincount(c, den)
        v = d_ > 0
        total += float((n_[v] / d_[v]).sum())
        cells += int(v.sum())
    return total, cells


def evaluate(rec: np.ndarray, scans: list[tuple[np.ndarray, np.ndarray]], tolerances, voxel: float = 0.01,
             r0: float = 0.001125, div_deg: float = 0.011, curve_points: int = 40) -> dict:
    """rec [N,3] global frame; scans: [(points in scanner frame [M,3], global_T_mesh)]. Returns scores,
    per-point flags and a dense tolerance curve."""
    tols = np.array(sorted(tolerances), np.float64)
    rec = np.asarray(rec, np.float32).astype(np.float64)
    grid_t = np.unique(np.concatenate([tols, np.geomspace(tols[0] / 5, tols[-1], curve_points)]))
    # completeness: GT points in the global frame, nearest reconstruction point within max(t)
    gt = np.concatenate([(s @ T[:3, :3].T + T[:3, 3]) for s, T in scans]).astype(np.float32).astype(np.float64)
    gt = gt[spatial_order(gt, 0.1)]
    if len(rec):
        d_gt, _ = cKDTree(rec).query(gt, k=1, distance_upper_bound=np.nextafter(tols[-1], np.inf), workers=-1)
    else:
        d_gt = np.full(len(gt), np.inf)
    d2_gt = d_gt**2
    gt_ids = [cell_ids(gt, voxel, s) for s in SHIFTS]
    n_gt_cells = sum(int(c.max()) + 1 for c in gt_ids) if len(gt) else 0
    # accuracy: laser-beam visibility against every scan
    d2min = np.full(len(rec), np.inf)
    front = np.zeros(len(rec), bool)
    tan_div = np.tan(np.deg2rad(div_deg))
    for s, T in scans:
        R, t = T[:3, :3], T[:3, 3]
        q = np.asarray(s, np.float64)
        qn = np.linalg.norm(q, axis=1)
        keep = qn > 0
        q, qn = q[keep], qn[keep]
        qdir = q / qn[:, None]
        p_s = (rec - t) @ R  # R^T (p - t) for row vectors
        d2, fr = _beam_hits(p_s, qdir, qn, cKDTree(qdir), q, r0, tan_div)
        d2min = np.minimum(d2min, d2)
        front |= fr
    rec_ids = [cell_ids(rec, voxel, s) for s in SHIFTS]

    def scores_at(t):
        complete = d2_gt <= t * t
        c_sum = sum(float((np.bincount(c, complete) / np.bincount(c)).sum()) for c in gt_ids)
        comp = c_sum / n_gt_cells if n_gt_cells else 0.0
        accurate = d2min <= t * t
        a_sum, a_cells = _cell_mean(rec_ids, accurate.astype(float), (accurate | front).astype(float))
        acc = a_sum / a_cells if a_cells else 0.0
        f1 = 2 * acc * comp / (acc + comp) if acc + comp > 0 else 0.0
        return acc, comp, f1

    table = np.array([scores_at(t) for t in tols]) if len(rec) else np.zeros((len(tols), 3))
    curve = np.array([scores_at(t) for t in grid_t]) if len(rec) else np.zeros((len(grid_t), 3))
    return {"tolerances": tols, "table": table, "curve_t": grid_t, "curve": curve, "gt": gt, "d2_gt": d2_gt,
            "d2_rec": d2min, "front": front, "n_gt_cells": n_gt_cells}


def evaluate_file(cloud: Path, conf) -> dict:
    """Read the cloud and the scans of conf.eth3d, score, and build the report entry."""
    timer = log.Timer()
    mlp = find_mlp(conf.eth3d)
    entries = parse_mlp(mlp)
    scans = []
    for ply, T in entries:
        pts = io.read_ply(ply)["xyz"]
        scans.append((pts, T))
    data = io.read_ply(cloud)
    rec = data["xyz"][np.isfinite(data["xyz"]).all(1)]
    notes = []
    if double_coordinates(cloud):
        notes.append("this PLY stores double x/y/z: read correctly here, but the official ETH3D evaluator "
                     "silently loads such files as all zeros and scores 0; save float32 coordinates to submit")
    res = evaluate(rec, scans, conf.tolerances, conf.voxel_size, conf.beam_start_radius, conf.beam_divergence_deg)
    tab = res["table"]
    n_obs = int((np.isfinite(res["d2_rec"]) | res["front"]).sum())
    if len(rec) and n_obs == 0:
        notes.append("no reconstruction point lies inside any scanner beam (all unobserved): is the cloud in the "
                     "ETH3D global frame (the frame of the provided image poses), in metres?")
        log.warn(notes[-1])
    name = mlp.parent.parent.name if mlp.parent.name == "dslr_scan_eval" else mlp.stem
    scores = {"tolerances": res["tolerances"].tolist(), "accuracy": tab[:, 0].tolist(),
              "completeness": tab[:, 1].tolist(), "f1": tab[:, 2].tolist(), "n_points": int(len(rec)),
              "n_gt_points": int(len(res["gt"])), "n_observed": n_obs}
    x = res["curve_t"].tolist()
    plots = [{"file": "eth3d_f1.png", "title": f"ETH3D {name}: scores vs tolerance", "xlabel": "tolerance (m)",
              "ylabel": "score", "x": scores["tolerances"], "logx": True,
              "series": {"F1": scores["f1"], "accuracy": scores["accuracy"], "completeness": scores["completeness"]}},
             {"file": "eth3d_cumulative.png", "title": f"ETH3D {name}: cumulative accuracy and completeness",
              "xlabel": "tolerance (m)", "ylabel": "fraction (cell-averaged)", "x": x, "logx": True,
              "series": {"accuracy": res["curve"][:, 0].tolist(), "completeness": res["curve"][:, 1].tolist(),
                         "F1": res["curve"][:, 2].tolist()}}]
    vis = []
    for t in res["tolerances"]:
        comp_rgb = np.where((res["d2_gt"] <= t * t)[:, None], GREEN, RED).astype(np.uint8)
        acc = res["d2_rec"] <= t * t
        acc_rgb = np.where(acc[:, None], GREEN, np.where(res["front"][:, None], RED, BLUE)).astype(np.uint8)
        vis += [{"file": f"completeness.tolerance_{t:g}.ply", "xyz": res["gt"], "rgb": comp_rgb},
                {"file": f"accuracy.tolerance_{t:g}.ply", "xyz": rec, "rgb": acc_rgb}]
    return {"benchmark": "eth3d", "name": name, "source": str(cloud), "scores": scores, "plots": plots, "vis": vis,
            "notes": notes, "seconds": timer.elapsed, "input": {"mlp": str(mlp), "scans": [str(p) for p, _ in entries]},
            "options": {"voxel_size": conf.voxel_size, "beam_start_radius": conf.beam_start_radius,
                        "beam_divergence_deg": conf.beam_divergence_deg}}
