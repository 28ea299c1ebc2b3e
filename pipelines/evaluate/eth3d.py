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
from fractions import Fraction
from pathlib import Path

import numpy as np

from .. import log
from ..errors import GomvsError
from . import eth3d_float as f32
from . import native
from .points import cell_ids, read_xyz, spatial_order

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


def parse_float32(text: str) -> np.float32:
    """A decimal number read straight into a float, as ``std::istream >> float`` does (the nearest
    float32, ties to even), not through a double first, which can round twice."""
    d = float(text)
    f = np.float32(d)
    if not np.isfinite(f) or float(f) == d:
        return f
    exact = Fraction(text.strip())
    cands = [np.nextafter(f, np.float32(-np.inf)), f, np.nextafter(f, np.float32(np.inf))]
    err = [abs(Fraction(float(c)) - exact) for c in cands]
    best = min(err)
    ties = [c for c, e in zip(cands, err) if e == best]
    return min(ties, key=lambda c: int(np.array(c).view(np.uint32)) & 1)  # even mantissa on a tie


def parse_mlp(path: Path) -> list[tuple[Path, np.ndarray]]:
    """[(scan ply, global_T_mesh 4x4 float32)] of the first <MeshGroup>, as the official tool reads
    it: into an Eigen::Matrix4f, so every later step starts from the float matrix."""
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
            T = np.array([parse_float32(x) for x in (mat.text or "").split()], np.float32).reshape(4, 4)
        except (AttributeError, ValueError):
            raise GomvsError(f"{path}: the matrix of {name} is not 16 numbers") from None
        if not np.isfinite(T).all():
            raise GomvsError(f"{path}: the matrix of {name} contains NaN or inf")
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
    return any(line.split()[:3] in (["property", "double", "x"], ["property", "float64", "x"])
               for line in head)


# ------------------------------------------------------------------------------------------ scoring
def _beam_hits(p_s: np.ndarray, scan: dict, r0: float, tan_div: np.float32,
               chunk: int = 200_000, big_box: int = 64) -> tuple[np.ndarray, np.ndarray]:
    """For points p_s [N,3] float32 in one scanner's frame: (min |q - p_s|^2 over relevant scan
    points q, float32, inf if none; any relevant q with q^.p_s < |q|).

    The candidates are ClassifyPoint's own: the scan points in the cells of each point's box on
    the 2048 x 1024 azimuth/inclination grid (:func:`eth3d_float.box_candidates`); relevance is its
    float32 test, q^.p >= 0 and |p - (q^.p) q^|^2 <= beam^2. Points whose box spans more than
    ``big_box`` cells (next to the scanner, or near the poles) take their candidates from a KD-tree
    over the ray directions instead, with a margin far above float32 rounding, then the same box
    and float tests."""
    n = len(p_s)
    d2min = np.full(n, np.inf, np.float32)
    front = np.zeros(n, bool)
    r = np.sqrt(f32.sqnorm3(p_s))
    ok = r > 1e-9  # a point on the scanner itself has no direction: unobserved
    beam = f32.beam_radius(r, r0, tan_div)
    beam2 = beam * beam
    box = f32.grid_box(p_s, beam)
    q, qdir, qn = scan["q"], scan["qdir"], scan["qn"]

    def test(i, j, check_box):
        p, u = p_s[i], qdir[j]
        dot = f32.dot3(u, p)
        rel = (dot >= 0) & (f32.sqnorm3(p - dot[:, None] * u) <= beam2[i])
        if check_box:
            rel &= f32.in_box(scan["cell_az"][j], scan["cell_inc"][j], box, i)
        i, j, dot = i[rel], j[rel], dot[rel]
        np.minimum.at(d2min, i, f32.sqnorm3(q[j] - p_s[i]))
        front[i[dot < qn[j]]] = True

    cells = np.minimum(box[1] - box[0] + 1, f32.CELLS_AZIMUTH) * (box[3] - box[2] + 1)
    small = np.flatnonzero(ok & (cells <= big_box))
    for a in range(0, len(small), chunk):
        test(*f32.box_candidates(box, scan["order"], scan["start"], small[a:a + chunk]), False)
    big = np.flatnonzero(ok & (cells > big_box))
    if len(big):
        from scipy.spatial import cKDTree  # (imported on use: 0.2 s, which the C paths never need)

        r64 = r[big].astype(np.float64)
        sin_t = np.minimum(1.0, beam[big].astype(np.float64) / r64)
        chord = 2 * np.sin(np.arcsin(sin_t) / 2) * (1 + 1e-4) + 1e-9
        pdir = p_s[big].astype(np.float64) / r64[:, None]
        tree = cKDTree(qdir.astype(np.float64))
        group = np.floor(np.log2(chord) * 2)  # powers of sqrt 2: one fixed-radius search per group
        for g in np.unique(group):
            sel = np.flatnonzero(group == g)
            for a in range(0, len(sel), chunk // 10):
                sub = sel[a:a + chunk // 10]
                pairs = cKDTree(pdir[sub]).sparse_distance_matrix(tree, float(chord[sub].max()),
                                                                  output_type="ndarray")
                test(big[sub[pairs["i"]]], pairs["j"], True)
    return d2min, front


def _classify_native(rec: np.ndarray, q: np.ndarray, T: np.ndarray, r0: float, tan_div: np.float32,
                     d2min: np.ndarray, front: np.ndarray) -> bool:
    """The whole per-scan step (scan grid, transform, box, beam test) as C loops, updating d2min /
    front in place; False where the kernels do not build (then the numpy path runs)."""
    if native.scan_lib() is None or not len(rec):
        return False
    Rt, Tt = f32.to_scan_matrix(T)
    grid = native.ScanGrid(q, f32.EXTENT_AZIMUTH, f32.EXTENT_INCLINATION)
    consts = (f32.EXTENT_AZIMUTH, f32.EXTENT_INCLINATION, f32.PI)
    return native.classify(rec, np.r_[Rt.ravel(), Tt], grid, np.float32(r0), tan_div, consts, d2min, front)


def prepare_scan(q: np.ndarray) -> dict:
    """A scan's points in its own frame as ComputeAccuracy keeps them: float32 points, their norms,
    directions (q / |q|, Eigen's normalized()), and their azimuth/inclination grid cells."""
    q = np.asarray(q, np.float32)
    qn = np.sqrt(f32.sqnorm3(q))
    keep = qn > 0
    q, qn = q[keep], qn[keep]
    qdir = q / qn[:, None]
    _, az, inc = f32.spherical(q)
    cell_az, cell_inc = f32.grid_cells(az, inc)
    order, start = f32.grid_index(cell_az, cell_inc)
    return {"q": q, "qn": qn, "qdir": qdir, "cell_az": cell_az, "cell_inc": cell_inc, "order": order,
            "start": start}


def nearest_d2(rec: np.ndarray, gt: np.ndarray, radius: float) -> np.ndarray:
    """[M] float32: for each GT point (gt [M,3] float32) the squared distance to its nearest
    reconstruction point (rec [N,3] float32) as FLANN's L2_Simple sums it, ((dx^2 + dy^2) + dz^2) in
    float; exact within ``radius``, inf or larger beyond.

    Where the C kernels build, a hash grid of cubes answers every GT point with a reconstruction
    point among its 27 cubes (2-3x faster than a KD-tree: the build is a radix sort, a query reads
    the few cubes nearer than its best point so far); only GT points in holes of the reconstruction
    go to a KD-tree."""
    d2 = np.full(len(gt), np.inf, np.float32)
    if not len(rec) or not len(gt):
        return d2
    far = np.ones(len(gt), bool)
    finite = np.isfinite(gt).all(1)
    if native.scan_lib() is not None and finite.any():
        box = gt if finite.all() else gt[finite]
        lo, hi = box.min(0).astype(np.float64) - radius, box.max(0).astype(np.float64) + radius
        # cubes of radius / 6 (8 cm at ETH3D's 0.5 m), or smaller where they would hold more than 64
        # reconstruction points around GT points (then about 16, scaled as for points on a surface):
        # a query reads a few cache-hot cubes. At most ~2^40 cubes, so that the keys stay small
        floor_h = float(np.prod(hi - lo)) ** (1 / 3) / 2.0**13
        h = max(radius / 6, floor_h)
        grid = native.NearestGrid(rec, h, lo, hi)
        seen = grid.counts(gt[finite][:: max(1, int(finite.sum()) // 4096)])
        per_cube = float(seen.mean()) if seen.any() else 1.0
        if per_cube > 64:
            grid = native.NearestGrid(rec, max(h * float(np.sqrt(16 / per_cube)), floor_h), lo, hi)
        # (reconstruction points farther than radius from the GT box: left out)
        d2, far = grid.query(gt, radius)
    if far.any():
        from scipy.spatial import cKDTree  # (imported on use: 0.2 s, which the grid alone never needs)

        # sliding-midpoint tree without shrunk node boxes: builds 4x faster, the same nearest distances
        tree = cKDTree(rec, balanced_tree=False, compact_nodes=False)
        idx = np.flatnonzero(far & finite)  # a GT point with NaN coordinates is never complete
        d, j = tree.query(gt[idx], k=1, distance_upper_bound=radius, workers=-1)
        hit = np.isfinite(d)
        idx, diff = idx[hit], gt[idx[hit]] - rec[j[hit]]
        d2[far] = np.inf
        d2[idx] = (diff[:, 0] * diff[:, 0] + diff[:, 1] * diff[:, 1]) + diff[:, 2] * diff[:, 2]
    return d2


def completeness_sweep(d2_gt: np.ndarray, gt_ids: list[np.ndarray], t2: np.ndarray) -> np.ndarray:
    """Completeness at every squared tolerance of ``t2`` (ascending) at once: the sum over cells of
    complete/points equals the sum over complete points of 1/points-of-their-cell, so one sort of
    the distances and a cumulative sum give every tolerance."""
    n_cells = sum(int(c.max()) + 1 for c in gt_ids) if len(d2_gt) else 0
    if n_cells == 0:
        return np.zeros(len(t2))
    w = sum(1.0 / np.bincount(c)[c] for c in gt_ids)
    # squared distances are >= 0 or inf: as +0 (x + 0 turns -0 into +0) their float bits sort as the
    # values do, so the C radix sort gives numpy's stable argsort, 2x faster
    bits = (d2_gt + np.float32(0)).view(np.uint32).astype(np.int64) if d2_gt.dtype == np.float32 else None
    order = native.radix_argsort(bits) if bits is not None else None
    order = np.argsort(d2_gt, kind="stable") if order is None else order
    cw = np.r_[0.0, np.cumsum(w[order])]
    return cw[np.searchsorted(d2_gt[order], t2, side="right")] / n_cells


def accuracy_sweep(d2: np.ndarray, front: np.ndarray, rec_ids: list[np.ndarray],
                   t2: np.ndarray) -> np.ndarray:
    """Accuracy at every squared tolerance of ``t2`` (ascending) at once: mean over cells with valid
    (accurate or inaccurate) points of accurate/valid, the ratio a float division as in the C++.

    A point becomes accurate at the first tolerance with d2 <= t^2 and valid then too, or from the
    start if it lies in front of a measured point. Sweeping the tolerances upwards, only the cells
    of the points that change are updated, so all tolerances cost one pass over the points."""
    K = len(t2)
    first_acc = np.searchsorted(t2, d2, side="left")  # K: accurate at no tolerance
    first_valid = np.where(front, 0, first_acc)
    fast = native.accuracy_sweep(first_acc, first_valid, rec_ids, K)  # the same sweep as a C loop
    if fast is not None:
        total, cells = fast
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(cells > 0, total / np.maximum(cells, 1), 0.0)
    total, cells = np.zeros(K), np.zeros(K)
    for c in rec_ids:
        n = int(c.max()) + 1 if len(c) else 0
        A, V = np.zeros(n), np.zeros(n)
        ratio = np.zeros(n)
        run_sum, run_cells = 0.0, 0
        oa, ov = np.argsort(first_acc, kind="stable"), np.argsort(first_valid, kind="stable")
        sa = np.searchsorted(first_acc[oa], np.arange(K + 1))
        sv = np.searchsorted(first_valid[ov], np.arange(K + 1))
        for k in range(K):
            ia, iv = c[oa[sa[k]:sa[k + 1]]], c[ov[sv[k]:sv[k + 1]]]
            touched = np.unique(np.concatenate([ia, iv]))
            run_cells += int((V[touched] == 0).sum())
            np.add.at(A, ia, 1)
            np.add.at(V, iv, 1)
            new = (A[touched].astype(np.float32) / V[touched].astype(np.float32)).astype(np.float64)
            run_sum += float((new - ratio[touched]).sum())
            ratio[touched] = new
            total[k] += run_sum
            cells[k] += run_cells
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(cells > 0, total / np.maximum(cells, 1), 0.0)


def _scores(acc: np.ndarray, comp: np.ndarray) -> np.ndarray:
    """[K,3] accuracy, completeness, F1, stored as the C++ stores them (float), F1 in float."""
    a, c = np.float32(acc), np.float32(comp)
    with np.errstate(invalid="ignore", divide="ignore"):
        f1 = np.where((a > 0) | (c > 0), np.float32(2) * (a * c) / (a + c), np.float32(0))
    return np.c_[a, c, f1].astype(np.float64)


def evaluate(rec: np.ndarray, scans: list[tuple[np.ndarray, np.ndarray]], tolerances, voxel: float = 0.01,
             r0: float = 0.001125, div_deg: float = 0.011, curve_points: int = 40) -> dict:
    """rec [N,3] global frame; scans: [(points in scanner frame [M,3], global_T_mesh 4x4)]. Returns
    scores, per-point flags and a dense tolerance curve. Everything the official program does in
    float (positions, transforms, squared distances and tolerances, cells) is done in float32."""
    tols = np.array(sorted(tolerances), np.float64)
    tols2 = np.float32(tols) * np.float32(tols)  # float tolerances squared in float
    rec_in = np.asarray(rec, np.float32)
    # work on a spatially sorted copy: KD-tree build and queries, the beam loop's scan-grid reads and
    # the cell-id hashing all run in coherent memory order (per-point results are put back at the end)
    perm = spatial_order(rec_in, 0.1)
    rec = rec_in[perm]
    grid_t = np.unique(np.concatenate([tols, np.geomspace(tols[0] / 5, tols[-1], curve_points)]))
    # completeness: GT points in the global frame (PCL's float transform), nearest reconstruction point
    gt = (np.concatenate([f32.scan_to_global(s, T) for s, T in scans]) if scans
          else np.zeros((0, 3), np.float32))
    gt = gt[spatial_order(gt, 0.1)]
    d2_gt = nearest_d2(rec, gt, tols[-1] * (1 + 1e-5))
    d2_gt[d2_gt > tols2[-1]] = np.inf
    gt_ids = [cell_ids(gt, voxel, s) for s in SHIFTS]
    n_gt_cells = sum(int(c.max()) + 1 for c in gt_ids) if len(gt) else 0
    # accuracy: laser-beam visibility against every scan
    d2min = np.full(len(rec), np.inf, np.float32)
    front = np.zeros(len(rec), bool)
    tan_div = f32.tan_divergence(div_deg)
    for s, T in scans:
        if not _classify_native(rec, s, T, r0, tan_div, d2min, front):
            d2, fr = _beam_hits(f32.global_to_scan(rec, T), prepare_scan(s), r0, tan_div)
            d2min = np.minimum(d2min, d2)
            front |= fr
    rec_ids = [cell_ids(rec, voxel, s) for s in SHIFTS]
    grid_t2 = np.float32(grid_t) * np.float32(grid_t)
    every = np.unique(np.concatenate([tols2, grid_t2]))  # one sweep for the table and the curve
    if len(rec):
        at = _scores(accuracy_sweep(d2min, front, rec_ids, every), completeness_sweep(d2_gt, gt_ids, every))
    else:
        at = np.zeros((len(every), 3))
    table, curve = at[np.searchsorted(every, tols2)], at[np.searchsorted(every, grid_t2)]
    d2_rec, front_rec = np.empty_like(d2min), np.empty_like(front)
    d2_rec[perm], front_rec[perm] = d2min, front  # back to the input order
    d2min, front = d2_rec, front_rec
    return {"tolerances": tols, "tolerances_squared": tols2, "table": table, "curve_t": grid_t,
            "curve": curve,
            "gt": gt, "d2_gt": d2_gt, "d2_rec": d2min, "front": front, "n_gt_cells": n_gt_cells}


def evaluate_file(cloud: Path, conf) -> dict:
    """Read the cloud and the scans of conf.eth3d, score, and build the report entry."""
    timer = log.Timer()
    mlp = find_mlp(conf.eth3d)
    entries = parse_mlp(mlp)
    scans = [(read_xyz(ply), T) for ply, T in entries]
    xyz = read_xyz(cloud)
    finite = np.isfinite(xyz).all(1)
    rec = xyz if finite.all() else xyz[finite]
    if len(rec) == 0:
        raise GomvsError(f"{cloud}: the cloud has no points with finite coordinates ({len(xyz)} vertices); "
                         "nothing to score (did fusion keep any points?)")
    notes = []
    if double_coordinates(cloud):
        notes.append("this PLY stores double x/y/z: read correctly here, but the official ETH3D evaluator "
                     "silently loads such files as all zeros and scores 0; save float32 coordinates to "
                     "submit")
    res = evaluate(rec, scans, conf.tolerances, conf.voxel_size, conf.beam_start_radius,
                   conf.beam_divergence_deg)
    tab = res["table"]
    n_obs = int((np.isfinite(res["d2_rec"]) | res["front"]).sum())
    if len(rec) and n_obs == 0:
        notes.append("no reconstruction point lies inside any scanner beam (all unobserved): is the "
                     "cloud in the ETH3D global frame (the frame of the provided image poses), in metres?")
        log.warn(notes[-1])
    name = mlp.parent.parent.name if mlp.parent.name == "dslr_scan_eval" else mlp.stem
    scores = {"tolerances": res["tolerances"].tolist(), "accuracy": tab[:, 0].tolist(),
              "completeness": tab[:, 1].tolist(), "f1": tab[:, 2].tolist(), "n_points": int(len(rec)),
              "n_gt_points": int(len(res["gt"])), "n_observed": n_obs}
    x = res["curve_t"].tolist()
    plots = [{"file": "eth3d_f1.png", "title": f"ETH3D {name}: scores vs tolerance",
              "xlabel": "tolerance (m)", "ylabel": "score", "x": scores["tolerances"], "logx": True,
              "series": {"F1": scores["f1"], "accuracy": scores["accuracy"],
                         "completeness": scores["completeness"]}},
             {"file": "eth3d_cumulative.png", "title": f"ETH3D {name}: cumulative accuracy and completeness",
              "xlabel": "tolerance (m)", "ylabel": "fraction (cell-averaged)", "x": x, "logx": True,
              "series": {"accuracy": res["curve"][:, 0].tolist(), "completeness": res["curve"][:, 1].tolist(),
                         "F1": res["curve"][:, 2].tolist()}}]
    vis = []
    front = res["front"].view(np.uint8)
    for t, t2 in zip(res["tolerances"], res["tolerances_squared"]):
        missed = (res["d2_gt"] > t2).view(np.uint8)  # 0 complete (green), 1 not (red)
        # 0 accurate (green), 1 in front (red), 2 unobserved (blue)
        inacc = (res["d2_rec"] > t2).view(np.uint8)
        vis += [{"file": f"completeness.tolerance_{t:g}.ply", "xyz": res["gt"], "classes": missed,
                 "palette": [GREEN, RED]},
                {"file": f"accuracy.tolerance_{t:g}.ply", "xyz": rec,
                 "classes": inacc * (np.uint8(2) - front), "palette": [GREEN, RED, BLUE]}]
    return {"benchmark": "eth3d", "name": name, "source": str(cloud), "scores": scores, "plots": plots,
            "vis": vis,
            "notes": notes, "seconds": timer.elapsed,
            "input": {"mlp": str(mlp), "scans": [str(p) for p, _ in entries]},
            "options": {"voxel_size": conf.voxel_size, "beam_start_radius": conf.beam_start_radius,
                        "beam_divergence_deg": conf.beam_divergence_deg}}
