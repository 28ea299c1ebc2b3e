"""Mesh and cloud against ground truth: the figures bench_mesh.py and the tests use.

All distances are in scene units. The GT is a triangle mesh (the exact surface) plus points
sampled on the part of it some view sees (synth's gt/points.ply), so completeness asks only for
surface that could have been reconstructed.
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


def mesh_scores(vertices, triangles, gt_vertices, gt_triangles, gt_points, tol: float,
                samples: int = 200_000) -> dict:
    """accuracy_median: median vertex-to-GT distance; far_area: fraction of the mesh's area farther
    than ``tol`` from GT (estimated with ``samples`` area-uniform points); completeness: fraction of
    GT points within ``tol`` of the mesh surface; area: total mesh area."""
    v_dist = distance_to_mesh(vertices, gt_vertices, gt_triangles)
    on_mesh = sample_triangles(np.asarray(vertices), np.asarray(triangles), samples)
    far = distance_to_mesh(on_mesh, gt_vertices, gt_triangles) > tol
    tri = np.asarray(vertices, np.float64)[triangles]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1).sum()
    comp = distance_to_mesh(gt_points, vertices, triangles) <= tol
    return dict(accuracy_median=float(np.median(v_dist)), accuracy_mean=float(v_dist.mean()),
                far_area=float(far.mean()), completeness=float(comp.mean()), area=float(area),
                vertices=int(len(vertices)), triangles=int(len(triangles)))


def cloud_scores(xyz, gt_vertices, gt_triangles, gt_points, tol: float) -> dict:
    """The same figures for a point cloud: accuracy (point-to-GT, median), the fraction of points
    farther than ``tol`` (the cloud's 'far' share), completeness (GT points with a cloud point
    within ``tol``)."""
    from scipy.spatial import cKDTree

    d = distance_to_mesh(xyz, gt_vertices, gt_triangles)
    comp = cKDTree(xyz).query(gt_points, k=1, distance_upper_bound=tol)[0] <= tol
    return dict(accuracy_median=float(np.median(d)), accuracy_mean=float(d.mean()), far_points=float((d > tol).mean()),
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
