"""The mesh benchmark's figures: per point and per unit of area, against a case worked by hand.

A fused cloud is densest where its depth is best; the per-area figures must undo that weighting
(each point standing for the area around it), or a mesh that tiles the surface evenly is compared
with the cloud's best part only.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import brentq
from scipy.special import erf

from pipelines.mesh import metrics

TOL = 0.02


def _plane():
    """GT: the square [-1, 1]^2 at z = 0 (two triangles), metres."""
    v = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], np.float64)
    return v, np.array([[0, 1, 2], [0, 2, 3]], np.int32)


def test_per_area_figures_undo_a_density_that_follows_accuracy():
    """Left half: 16x denser points, 1 mm noise; right half (same area): 10 mm noise.

    Per area, the median |error| m solves 0.5 P(|N(0,1mm)| < m) + 0.5 P(|N(0,10mm)| < m) = 0.5, and
    the far share is half the right half's P(|N(0,10mm)| > 2 cm) = 2.28 %; per point, both are
    dominated by the dense left half. Tolerance 10 % on the median (sampling of 42 500 points); the far
    share may read up to 30 % high, not low: a point 2 cm off the surface has its k-th neighbour
    farther in 3D than along the surface, so it weighs (1 + z^2 / r^2) more (r ~ 4.5 cm here)."""
    rng = np.random.default_rng(5)
    gv, gt = _plane()

    def half(n, x0, sigma):
        xy = rng.uniform([x0, -1], [x0 + 1, 1], (n, 2))
        return np.column_stack([xy, rng.normal(0, sigma, n)])

    pts = np.vstack([half(40_000, -1, 0.001), half(2_500, 0, 0.010)])
    gp = np.column_stack([rng.uniform(-1, 1, (20_000, 2)), np.zeros(20_000)])
    s = metrics.cloud_scores(pts, gv, gt, gp, TOL)

    def cdf(m, sigma):
        return erf(m / (sigma * np.sqrt(2)))

    m_area = brentq(lambda m: 0.5 * cdf(m, 0.001) + 0.5 * cdf(m, 0.010) - 0.5, 1e-6, 0.05)
    far_area = 0.5 * (1 - cdf(TOL, 0.010))
    assert abs(s["accuracy_median_area"] - m_area) <= 0.1 * m_area, (s, m_area)
    assert far_area <= s["far_area"] <= 1.3 * far_area, (s, far_area)
    # per point: the dense accurate half wins (median ~0.7 mm, far ~0.13 %), far below the per-area figures
    assert s["accuracy_median"] < 0.5 * m_area and s["far_points"] < 0.2 * far_area, s



def test_mesh_per_area_accuracy_follows_area_not_vertices():
    """A mesh of the GT plane in two pieces: x < -0.2 exact on a fine grid (40 % of the area, most
    vertices), x > -0.2 lifted 3 mm on a coarse grid (60 % of the area). Per vertex the median is 0;
    per area it is 3 mm."""
    gv, gt = _plane()
    verts, tris = [], []
    for x0, x1, n, z in ((-1.0, -0.2, 161, 0.0), (-0.2, 1.0, 13, 0.003)):
        x, y = np.meshgrid(np.linspace(x0, x1, n), np.linspace(-1, 1, n))
        base = sum(len(v) for v in verts)
        verts.append(np.column_stack([x.ravel(), y.ravel(), np.full(x.size, z)]))
        i = np.arange(n * n).reshape(n, n)[:-1, :-1].ravel() + base
        tris += [np.column_stack([i, i + 1, i + n + 1]), np.column_stack([i, i + n + 1, i + n])]
    V, T = np.vstack(verts), np.vstack(tris).astype(np.int32)
    gp = np.column_stack([np.random.default_rng(1).uniform(-1, 1, (5_000, 2)), np.zeros(5_000)])
    ms = metrics.mesh_scores(V, T, gv, gt, gp, TOL, samples=20_000)
    assert ms["accuracy_median"] < 1e-6, ms
    assert abs(ms["accuracy_median_area"] - 0.003) < 1e-5, ms
    assert abs(ms["area"] - 4.0) < 1e-6 and ms["far_area"] == 0.0 and ms["completeness"] == 1.0, ms


def test_far_area_is_split_by_whether_the_points_under_it_are_wrong():
    """A mesh of the GT plane whose strip -0.2 < x < 0.4 (30 % of the area) is lifted 5 cm, and points
    on 10 mm steps: lifted with the mesh on -0.2 < x < 0.1 (the cloud's own wrong patch, 15 % of the area),
    on the GT under the rest of the strip (surface the mesher got wrong, the other 15 %). far_area is the
    whole strip, far_area_own only the part over right points; each of the strip's two 10 mm ramps adds
    ~0.1 m^2 (60 % of it above 2 cm), so of the 4.18 m^2 far is (1.18 + 0.12) / 4.18 = 0.31; for own,
    lifted surface up to 5 cm past x = 0.1 has a lifted point nearer than the right one 5 cm below, so it
    counts from x = 0.14: (0.52 + 0.06) / 4.18 = 0.139 (+-0.01, sampling). The cloud at the vertices is
    right for 85 % of them (median 0)."""
    gv, gt = _plane()
    n = 201
    x, y = np.meshgrid(np.linspace(-1, 1, n), np.linspace(-1, 1, n))
    lift = ((x > -0.2) & (x < 0.4)) * 0.05
    V = np.column_stack([x.ravel(), y.ravel(), lift.ravel()])
    i = np.arange(n * n).reshape(n, n)[:-1, :-1].ravel()
    T = np.vstack([np.column_stack([i, i + 1, i + n + 1]),
                   np.column_stack([i, i + n + 1, i + n])]).astype(np.int32)
    pts = np.column_stack([x.ravel(), y.ravel(), (((x > -0.2) & (x < 0.1)) * 0.05).ravel()])
    gp = np.column_stack([np.random.default_rng(2).uniform(-1, 1, (5_000, 2)), np.zeros(5_000)])
    ms = metrics.mesh_scores(V, T, gv, gt, gp, TOL, samples=40_000,
                             cloud=(pts, metrics.distance_to_mesh(pts, gv, gt)))
    assert abs(ms["far_area"] - 0.31) < 0.01 and abs(ms["far_area_own"] - 0.139) < 0.01, ms
    assert ms["accuracy_median_cloud_at_vertices"] < 1e-6, ms


def test_point_weighted_vertex_median_samples_the_surface_like_the_cloud():
    """One even grid over the GT plane, 0.5 mm above it on x < -0.2 (40 % of the area) and 5 mm above
    on the rest; the points lie on the GT, 16x denser on the left part. Per vertex the median is the
    right part's 5 mm (60 % of the vertices); weighted by the points near each vertex, the left part
    holds 0.4 * 16 / (0.4 * 16 + 0.6) = 91 % of the weight, so the median is its 0.5 mm: the same
    surface, scored as if its vertices were spread like the points."""
    gv, gt = _plane()
    n = 201
    x, y = np.meshgrid(np.linspace(-1, 1, n), np.linspace(-1, 1, n))
    V = np.column_stack([x.ravel(), y.ravel(), np.where(x < -0.2 + 1e-9, 0.0005, 0.005).ravel()])
    i = np.arange(n * n).reshape(n, n)[:-1, :-1].ravel()
    T = np.vstack([np.column_stack([i, i + 1, i + n + 1]),
                   np.column_stack([i, i + n + 1, i + n])]).astype(np.int32)
    rng = np.random.default_rng(3)
    left = np.column_stack([rng.uniform([-1, -1], [-0.2, 1], (64_000, 2)), np.zeros(64_000)])
    right = np.column_stack([rng.uniform([-0.2, -1], [1, 1], (6_000, 2)), np.zeros(6_000)])
    pts = np.vstack([left, right])
    gp = np.column_stack([rng.uniform(-1, 1, (5_000, 2)), np.zeros(5_000)])
    ms = metrics.mesh_scores(V, T, gv, gt, gp, TOL, samples=20_000, cloud=(pts, np.zeros(len(pts))))
    assert abs(ms["accuracy_median"] - 0.005) < 1e-6, ms
    assert abs(ms["accuracy_median_point_weighted"] - 0.0005) < 1e-6, ms
