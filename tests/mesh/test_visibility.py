"""The mesh's view tests: free-space evidence from depth maps against cases worked by hand, and a
known invented sheet in front of the views removed while the true surface is kept."""

from __future__ import annotations

import numpy as np

from pipelines.mesh import metrics
from pipelines.mesh.poisson import SurfaceParams, surface
from pipelines.mesh.visibility import DepthView, evidence
from pipelines.synth import make_scene, sample_surface
from pipelines.synth.cameras import sample_cameras
from pipelines.synth.render import render_view

TOL = 0.02


def test_evidence_counts_support_violation_and_hidden_by_hand():
    """One camera at the origin looking down +z at a wall z = 2 that covers the left half of the
    image only (the right half has no estimate). Vertices on the optical axis side of the wall:
    at z = 2.005 (within 0.5 %): support; at z = 1.5: seen through (violation); at z = 2.5:
    hidden (neither); on the right half: no estimate, neither, also one pixel from the wall's edge
    (its own pixel has no estimate, whatever the window holds). A vertex at z = 1.7 one pixel
    beside a step to a nearer wall (z = 1.2) is not seen through: the window's minimum is the
    near wall's (a silhouette's half-pixel slop is not evidence)."""
    h, w = 40, 40
    K = np.array([[40.0, 0, 19.5], [0, 40.0, 19.5], [0, 0, 1]])
    depth = np.zeros((h, w), np.float32)
    depth[:, :20] = 2.0
    depth[:, 10:12] = 1.2  # a narrow near wall: columns 10-11
    view = DepthView(depth, K, np.eye(4))

    def at(col, z):  # the 3D point at depth z that projects to pixel (col, row 20)
        return [(col - 19.5) * z / 40.0, (20 - 19.5) * z / 40.0, z]

    pts = np.array([at(5, 2.005), at(5, 1.5), at(5, 2.5), at(30, 1.5), at(20, 1.5), at(9, 1.7), at(5, 1.992)])
    support, through = evidence(pts, [view, view], rel=0.005)
    np.testing.assert_array_equal(support, [2, 0, 0, 0, 0, 0, 2])
    np.testing.assert_array_equal(through, [0, 2, 0, 0, 0, 0, 0])
    behind = np.array([at(5, 2.0)]) @ np.diag([1, 1, -1])  # behind the camera: not seen at all
    assert evidence(behind, [view], 0.005)[0].sum() == evidence(behind, [view], 0.005)[1].sum() == 0


def _views(scene, n=8, size=(160, 120), seed=3, noise=0.002):
    """GT depth of n cameras round the scene, with `noise` relative depth noise."""
    rng = np.random.default_rng(seed)
    out = []
    for cam in sample_cameras(scene, n, size, seed=seed):
        d = render_view(scene, cam, size, shadows=False)["depth"]
        d = np.where(d > 0, d * (1 + rng.normal(0, noise, d.shape)), 0).astype(np.float32)
        out.append(DepthView(d, cam.K, cam.extrinsic))
    return out


def test_invented_sheet_in_front_of_the_views_is_removed_and_true_surface_kept():
    """Points on an object scene's true surface (2 mm noise) plus a sheet of points floating
    between the first camera and the object (what a burst of wrong depth makes: fusion kept it, so
    the distance trim keeps Poisson's surface through it). The views' depth maps see the object
    behind the sheet: vis_free=2 removes the sheet's surface (under a tenth of it is left), and
    keeps the true surface (completeness within half a point)."""
    scene = make_scene("object", 5)
    xyz, nrm, rgb = sample_surface(scene, 60_000, seed=5)
    xyz = xyz + nrm * np.random.default_rng(5).normal(0, 0.002, (len(xyz), 1))
    views = _views(scene)
    centres = np.array([-v.E[:3, :3].T @ v.E[:3, 3] for v in views])
    # where the views look (the median of the surface points at their image centres), and half a
    # metre from there towards the cameras: space every view sees through
    look = np.median([c + v.E[2, :3] * v.depth[60, 80] for c, v in zip(centres, views)], 0)
    toward = centres.mean(0) - look
    toward /= np.linalg.norm(toward)
    a = np.cross(toward, [0, 0, 1.0])
    a /= np.linalg.norm(a)
    b = np.cross(toward, a)
    uv = np.random.default_rng(6).uniform(-0.2, 0.2, (4000, 2))  # a 40 cm square
    sheet = look + 0.5 * toward + uv[:, :1] * a + uv[:, 1:] * b
    assert metrics.distance_to_mesh(sheet, scene.vertices, scene.triangles).min() > 0.1  # it is invented
    pts = np.vstack([xyz, sheet])
    nn = np.vstack([nrm, np.tile(toward, (len(sheet), 1))])
    col = np.vstack([rgb, np.full((len(sheet), 3), 200, np.uint8)])
    gt = sample_surface(scene, 20_000, seed=7)[0]
    def sheet_area(m):  # m^2 of mesh within 3 cm of the sheet's square
        V, T = m["vertices"].astype(np.float64), m["triangles"]
        area = 0.5 * np.linalg.norm(np.cross(V[T[:, 1]] - V[T[:, 0]], V[T[:, 2]] - V[T[:, 0]]), axis=1).sum()
        q = metrics.sample_triangles(V, T, 200_000) - (look + 0.5 * toward)
        on = (np.abs(q @ toward) < 0.03) & (np.abs(q @ a) < 0.2) & (np.abs(q @ b) < 0.2)
        return area * on.mean()

    def score(m):
        return metrics.mesh_scores(m["vertices"], m["triangles"], scene.vertices, scene.triangles, gt, TOL,
                                   50_000)

    plain = surface(pts, nn, col, SurfaceParams())
    cut = surface(pts, nn, col, SurfaceParams(vis_free=2), views=lambda: iter(views))
    p, c = score(plain), score(cut)
    assert plain["stats"]["trimmed_seen_through"] == 0 < cut["stats"]["trimmed_seen_through"]
    assert sheet_area(plain) > 0.5 * 0.16, sheet_area(plain)  # the sheet is there without the test (0.16 m^2)
    assert sheet_area(cut) < 0.1 * sheet_area(plain), (sheet_area(cut), sheet_area(plain))
    assert c["far_area"] < p["far_area"], (p, c)
    assert c["completeness"] >= p["completeness"] - 0.005, (p, c)  # the true surface is kept
