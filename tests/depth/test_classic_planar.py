"""Planar priors of the training-free method (pipelines/depth/classic/planar.py): the plane through
confident anchors gives exact depth inside a textureless planar patch, and triangles that bridge a
depth step are dropped rather than filling the gap with a slanted sheet."""

from __future__ import annotations

import torch

from pipelines.depth.classic import planar


def _K(h: int, w: int) -> torch.Tensor:
    return torch.tensor([[0.9 * w, 0, (w - 1) / 2], [0, 0.9 * w, (h - 1) / 2], [0, 0, 1.0]])


def _plane(h: int, w: int, K: torch.Tensor, n: torch.Tensor, off: float) -> torch.Tensor:
    """Depth of the plane n.X = off seen by K: [h,w]."""
    y, x = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32), indexing="ij")
    ray = torch.linalg.inv(K) @ torch.stack([x, y, torch.ones_like(x)]).reshape(3, -1)
    return (off / (n @ ray)).reshape(h, w)


def test_anchors_one_per_cell_nearest_the_centre():
    mask = torch.zeros(12, 12, dtype=torch.bool)
    mask[0, 0] = mask[2, 1] = True  # cell (0,0): (x=1, y=2) is nearer the centre (1.5, 1.5)
    mask[5, 9] = True  # cell (1,2)
    pts = planar.anchors(mask, 4)
    assert sorted(map(tuple, pts.tolist())) == [(1, 2), (9, 5)]


def test_slanted_textureless_plane_is_recovered_from_its_border():
    h, w = 96, 128
    K = _K(h, w)
    depth = _plane(h, w, K, torch.tensor([0.3, -0.2, 1.0]), 4.0)
    trusted = torch.zeros(h, w, dtype=torch.bool)
    trusted[:12] = trusted[-12:] = True  # texture only at the top and bottom bands
    trusted[:, :12] = trusted[:, -12:] = True
    want = ~trusted
    dp = planar.plane_depth(torch.where(trusted, depth, torch.zeros_like(depth)), trusted, K, want, cell=6, max_edge=1.0)
    got = dp[want] > 0
    assert got.float().mean() > 0.95  # the hole lies inside the anchors' hull
    rel = ((dp[want][got] - depth[want][got]).abs() / depth[want][got])
    assert rel.max() < 1e-4
    assert (dp[trusted] == 0).all()  # only the pixels asked for get a prior


def test_a_depth_step_is_not_bridged():
    h, w = 96, 128
    K = _K(h, w)
    near = _plane(h, w, K, torch.tensor([0.0, 0.0, 1.0]), 2.0)
    far = _plane(h, w, K, torch.tensor([0.0, 0.0, 1.0]), 6.0)
    depth = torch.where(torch.arange(w).view(1, w) < w // 2, near, far)
    trusted = torch.ones(h, w, dtype=torch.bool)
    trusted[:, w // 2 - 16: w // 2 + 16] = False  # the step lies inside an untrusted band
    dp = planar.plane_depth(depth, trusted, K, ~trusted, cell=8)
    band = dp[:, w // 2 - 16: w // 2 + 16]
    filled = band[band > 0]
    # triangles across the step stand along the rays (grazing) and are dropped: whatever is filled
    # lies on one of the two fronto-parallel planes (those touching the band's edge), not between
    assert (((filled - 2.0).abs() < 1e-3) | ((filled - 6.0).abs() < 1e-3)).all()
    assert filled.numel() < 0.5 * band.numel()


def test_too_few_anchors_gives_no_prior():
    h, w = 32, 32
    K = _K(h, w)
    depth = torch.full((h, w), 3.0)
    trusted = torch.zeros(h, w, dtype=torch.bool)
    trusted[5, 5] = trusted[20, 20] = True
    assert (planar.plane_depth(depth, trusted, K, ~trusted, cell=4) == 0).all()


def test_walls_room_is_completed_end_to_end(tmp_path):
    """A freshly seeded room with near-uniform walls (look `walls`, never tuned on), import -> depth ->
    fuse with defaults at 320x240: the planar completion must bring more of the pixels within 1 %
    and keep the fused cloud precise. Floors sit just below the figures measured on this seed and
    above what `planar=False` gives on the same scene (numbers beside the floors)."""
    import numpy as np

    from pipelines import io
    from pipelines.synth import render_scene
    from tests.depth.test_classic_targets import _chain, _fscore

    root = render_scene(tmp_path / "room", kind="room", views=8, size=(320, 240), seed=7311, look="walls",
                        points=40_000)
    ws = _chain(root, tmp_path / "ws")
    rel = []
    for v in range(8):
        gt = io.read_pfm(root / "gt" / "depth" / f"{v:08d}.pfm")
        d = io.read_pfm(ws.path("depth", f"{v:08d}.pfm"))
        m = gt > 0
        rel.append(np.where(d[m] > 0, np.abs(d[m] - gt[m]) / gt[m], np.inf))
    rel = np.concatenate(rel)
    px1, med = float((rel < 0.01).mean()), float(np.median(rel))
    (p2, _, f2), (p4, _, f4), (p10, _, f10) = _fscore(io.read_ply(ws.fused_path)["xyz"], root, (0.02, 0.04, 0.10))
    figures = dict(px1=px1, med=med, p4=p4, f2=f2, f4=f4, f10=f10)
    assert px1 > PX1_FLOOR and med < MED_CEIL, figures
    assert p4 > P4_FLOOR and f4 > F4_FLOOR and f10 > F10_FLOOR, figures


# Measured on seed 7311 with the defaults (on main after the flat-window confidence): px1 0.478, median
# 1.29 %, P@4 0.981, F@2/4/10 0.304 / 0.425 / 0.538; with planar=False (measured before that change):
# px1 0.440, median 2.38 %, P@4 0.982, F 0.286 / 0.406 / 0.526, which fails the px1 and median floors.
# The targets (0.80 / 0.88 / 0.93, 80 % within 1 %) are NOT met on this look.
PX1_FLOOR, MED_CEIL, P4_FLOOR, F4_FLOOR, F10_FLOOR = 0.45, 0.016, 0.95, 0.40, 0.50
