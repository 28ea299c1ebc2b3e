"""Mesh and cloud against ground truth: the figures bench_mesh.py and the tests use.

All distances are in scene units. The GT is a triangle mesh (the exact surface) plus points
sampled on the part of it some view sees (synth's gt/points.ply), so completeness asks only for
surface that could have been reconstructed.

Per point or per area. A fused cloud is sampled per pixel: it is dense where many views see a
surface from near, which is also where its depth is best, and sparse (and worse) far away. Its
plain per-point median therefore weighs the best surface most, while a Poisson mesh's vertices
tile its area evenly. So each set of figures comes twice: as the issue defines them (per point,
per vertex) and per unit of area (``*_area``: each cloud point weighted by the area it stands for,
mesh figures from area-uniform samples). Compare like with like: the per-area figures of both.
"""

from __future__ import annotations

import numpy as np


def _scene(vertices: np.ndarray, triangles: np.ndarray):
    import open3d as o3d

    mesh = o3d.t.geometry.TriangleMesh()
    mesh.vertex.positions = o3d.core.Tensor(np.ascontiguousarray(vertices, np.float32))
    mesh.triangle.indices = o3d.core.Tensor(np.ascontiguousarray(triangles, np.int32))
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(mesh)
    return rc


def distance_to_mesh(points: np.ndarray, vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Unsigned distance from each point [N,3] to the surface (vertices [V,3], triangles [T,3])."""
    import open3d as o3d

    if len(triangles) == 0:
        return np.full(len(points), np.inf)
    rc = _scene(vertices, triangles)
    return rc.compute_distance(o3d.core.Tensor(np.ascontiguousarray(points, np.float32))).numpy()


def sample_triangles(vertices: np.ndarray, triangles: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    """n area-uniform points on a triangle mesh [n,3]."""
    tri = vertices[triangles].astype(np.float64)  # [T,3,3]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(tri), n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    bary = np.stack([1 - s, s * (1 - r2), s * r2], 1)
    return np.einsum("nk,nkj->nj", bary, tri[pick])


def point_areas(xyz: np.ndarray, cap: float, k: int = 8) -> np.ndarray:
    """[N] surface area each point [N,3] stands for: pi r_k^2 / k, r_k its distance to the k-th
    neighbour (k points share that disc; the k-th, not the nearest, since fused points come in
    near-twin clumps). At most ``cap`` (an isolated outlier would otherwise weigh like a wall; on
    fused clouds the cap holds 11-25 % of the weight, and errs in the cloud's favour: its sparse points
    are its worst).
    Distances are in 3D, so a point a distance z off its surface weighs (1 + z^2 / r_k^2) more than
    the area it stands for: the per-area far share of a cloud reads a little high, never low."""
    from scipy.spatial import cKDTree

    kk = min(k, len(xyz) - 1)
    if kk < 1:
        return np.full(len(xyz), float(cap))
    rk = cKDTree(xyz).query(xyz, k=kk + 1, workers=-1)[0][:, kk]
    return np.minimum(np.pi * rk ** 2 / kk, cap)


def weighted_median(x: np.ndarray, w: np.ndarray) -> float:
    """The value below which half of the total weight lies (x [N], w [N] >= 0)."""
    order = np.argsort(x)
    cw = np.cumsum(w[order])
    return float(x[order][min(np.searchsorted(cw, 0.5 * cw[-1]), len(x) - 1)])


def mesh_scores(vertices, triangles, gt_vertices, gt_triangles, gt_points, tol: float,
                samples: int = 200_000, cloud=None) -> dict:
    """accuracy_median: median vertex-to-GT distance (the issue's figure); accuracy_median_area: the
    median over ``samples`` area-uniform points; far_area: fraction of the mesh's area farther than
    ``tol`` from GT (the same samples); completeness: fraction of GT points within ``tol`` of the
    mesh surface; area: total mesh area.

    With ``cloud`` = (xyz [N,3], distance of each point to GT [N]), the points the mesh was made
    from, also where its errors come from: far_area_own, the area farther than ``tol`` whose
    nearest point is itself within ``tol`` (surface the mesher made wrong; the rest of far_area
    lies on points that are wrong already), accuracy_median_cloud_at_vertices, the median GT
    distance of the point nearest each vertex (the cloud as the mesh samples it), and
    accuracy_median_point_weighted, the vertex median with each vertex weighted by the points within
    one median edge length of it: what a mesh of the same surface whose vertices were spread like the
    points (dense where the cloud is) would score; beside the cloud's per-point median it says how
    much of a per-vertex gap is where the vertices are rather than where the surface is."""
    v_dist = distance_to_mesh(vertices, gt_vertices, gt_triangles)
    on_mesh = sample_triangles(np.asarray(vertices), np.asarray(triangles), samples)
    s_dist = distance_to_mesh(on_mesh, gt_vertices, gt_triangles)
    far = s_dist > tol
    tri = np.asarray(vertices, np.float64)[triangles]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1).sum()
    comp = distance_to_mesh(gt_points, vertices, triangles) <= tol
    out = dict(accuracy_median=float(np.median(v_dist)), accuracy_mean=float(v_dist.mean()),
               accuracy_median_area=float(np.median(s_dist)), far_area=float(far.mean()),
               completeness=float(comp.mean()), area=float(area), vertices=int(len(vertices)),
               triangles=int(len(triangles)))
    if cloud is not None:
        from scipy.spatial import cKDTree

        xyz, p_dist = cloud
        tree = cKDTree(np.asarray(xyz, np.float64))
        near_far = np.asarray(p_dist)[tree.query(on_mesh[far], workers=-1)[1]] > tol
        out["far_area_own"] = float((~near_far).sum() / len(s_dist))
        vv = np.asarray(vertices, np.float64)
        out["accuracy_median_cloud_at_vertices"] = float(
            np.median(np.asarray(p_dist)[tree.query(vv, workers=-1)[1]]))
        e = vv[np.asarray(triangles)[:, [0, 1, 2]]] - vv[np.asarray(triangles)[:, [1, 2, 0]]]  # [T,3,3] edges
        edge = float(np.median(np.linalg.norm(e, axis=2)))
        w = tree.query_ball_point(vv, edge, workers=-1, return_length=True)  # [V] points near each vertex
        out["accuracy_median_point_weighted"] = weighted_median(v_dist, w) if w.sum() > 0 else float("nan")
    return out


def cloud_scores(xyz, gt_vertices, gt_triangles, gt_points, tol: float) -> dict:
    """The same figures for a point cloud: accuracy (point-to-GT, median), the fraction of points
    farther than ``tol`` (the cloud's 'far' share), completeness (GT points with a cloud point
    within ``tol``); accuracy_median_area / far_area: the same with each point weighted by the area
    it stands for (:func:`point_areas`, at most a disc of radius ``tol``: what one point covers
    for completeness)."""
    from scipy.spatial import cKDTree

    d = distance_to_mesh(xyz, gt_vertices, gt_triangles)
    comp = cKDTree(xyz).query(gt_points, k=1, distance_upper_bound=tol)[0] <= tol
    w = point_areas(np.asarray(xyz, np.float64), np.pi * tol ** 2)
    return dict(accuracy_median=float(np.median(d)), accuracy_mean=float(d.mean()),
                far_points=float((d > tol).mean()),
                accuracy_median_area=weighted_median(d, w), far_area=float(w[d > tol].sum() / w.sum()),
                completeness=float(comp.mean()), points=int(len(xyz)))


def fscores(xyz, gt_vertices, gt_triangles, gt_points, taus) -> list[tuple[float, float, float]]:
    """(precision, recall, F) per tolerance in ``taus``: precision = points [N,3] within tau of the GT
    surface, recall = GT points [M,3] with a point within tau (the benchmarks' fused-cloud F-score)."""
    from scipy.spatial import cKDTree

    d_prec = distance_to_mesh(xyz, gt_vertices, gt_triangles)
    d_rec = cKDTree(xyz).query(gt_points, k=1, distance_upper_bound=2 * max(taus))[0]
    out = []
    for t in taus:
        p, r = float((d_prec < t).mean()), float((d_rec < t).mean())
        out.append((p, r, 2 * p * r / max(p + r, 1e-12)))
    return out
