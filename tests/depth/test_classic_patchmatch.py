"""ACMM-style PatchMatch refinement (pipelines.depth.classic.patchmatch) on analytic rendered planes
with exact GT depth (tests/planes.py): the slanted-window cost is lowest at the true plane, the
refinement recovers a strongly slanted plane from a coarse fronto-parallel start, view selection
drops a source that sees something else, and planes found at 1/2 carry exactly to full resolution."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from planes import look_at, render_planes  # tests/planes.py

from pipelines.depth.classic import ClassicConf
from pipelines.depth.classic import cost as C
from pipelines.depth.classic import patchmatch as PM

W, H = 160, 120


def _cams(n_views=5):
    f = 0.9 * W
    K = np.array([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1.0]])
    xs = np.linspace(-0.6, 0.6, n_views)
    order = [n_views // 2] + [i for i in range(n_views) if i != n_views // 2]
    Es = [look_at([xs[i], 0.05 * (i % 2), 0.0], [0.0, 0.0, 4.5]) for i in order]
    return K, Es


@pytest.fixture(scope="module")
def slanted():
    """One plane tilted 50 degrees away from the reference camera, 5 views on an arc."""
    K, Es = _cams()
    s = np.deg2rad(50.0)
    n0 = np.array([0.0, np.sin(s), -np.cos(s)])
    imgs, depth, _ = render_planes([(n0, n0 @ np.array([0.0, 0.0, 4.0]))], K, Es, (W, H), seed=5)
    R = Es[0][:3, :3]
    n_cam = R @ n0
    n_cam = n_cam if n_cam[2] < 0 else -n_cam  # facing the reference camera
    return {"gray": C.to_gray(torch.tensor(imgs)), "K": torch.tensor(np.repeat(K[None], 5, 0), dtype=torch.float32),
            "E": torch.tensor(np.stack(Es), dtype=torch.float32), "depth": torch.tensor(depth),
            "normal": torch.tensor(n_cam, dtype=torch.float32)}


def _start(depth, seed=1):
    """A coarse start: 8x8 fronto-parallel blocks of the true depth, 2 % noise, normals facing the camera."""
    gen = torch.Generator().manual_seed(seed)
    blk = depth.view(H // 8, 8, W // 8, 8).mean((1, 3), keepdim=True).expand(H // 8, 8, W // 8, 8).reshape(H, W)
    start = blk * (1 + 0.02 * (torch.rand(H, W, generator=gen) - 0.5))
    nrm = torch.zeros(3, H, W)
    nrm[2] = -1
    return start, nrm


def _rel(d, gt):
    return ((d - gt).abs() / gt)[gt > 0]


def test_slanted_cost_is_lowest_at_the_true_plane(slanted):
    g, K, E, d = slanted["gray"], slanted["K"], slanted["E"], slanted["depth"][0]
    idx = torch.arange(H * W).view(H, W)[10:-10:3, 10:-10:3].reshape(-1)
    col = PM._Colour(idx, g, K, E, PM._window(5, 2), 0.05, 5.0, 1e-4)
    n_true = slanted["normal"].view(3, 1).expand(3, len(idx))
    fronto = torch.tensor([0.0, 0.0, -1.0]).view(3, 1).expand(3, len(idx))
    true = PM.plane_cost(col, g[1:], d.reshape(-1)[idx], n_true).mean(0)
    off = PM.plane_cost(col, g[1:], d.reshape(-1)[idx] * 1.01, n_true).mean(0)
    fp = PM.plane_cost(col, g[1:], d.reshape(-1)[idx], fronto).mean(0)
    assert float(true.median()) < 0.15  # the homography maps the window: ZNCC ~ 0.9 (resampling blur)
    assert (true < off).float().mean() > 0.9 and (true < fp).float().mean() > 0.9
    assert float(fp.median()) > 1.5 * float(true.median())  # a fronto-parallel window on a 50 degree slant


def test_refinement_recovers_a_slanted_plane_from_a_coarse_start(slanted):
    g, K, E, gt = slanted["gray"], slanted["K"], slanted["E"], slanted["depth"][0]
    start, nrm = _start(gt)
    conf = ClassicConf(pm_iters=3, pm_perturb=4)
    before = _rel(start, gt)
    out = PM.refine(g, K, E, start, nrm, conf)
    after = _rel(out["depth"], gt)
    # measured: within 1 % 0.30 -> 0.91, median 1.66 % -> 0.18 %
    assert float((before < 0.01).float().mean()) < 0.35
    assert float((after < 0.01).float().mean()) > 0.85 and float(after.median()) < 0.004
    ang = torch.rad2deg(torch.acos((out["normal"] * slanted["normal"].view(3, 1, 1)).sum(0).clamp(-1, 1)))
    assert float(ang[gt > 0].median()) < 8.0  # the normal turned from fronto-parallel (50 degrees off)
    again = PM.refine(g, K, E, start, nrm, conf)
    assert torch.equal(out["depth"], again["depth"])  # fixed-seed perturbations: reproducible


def test_view_selection_drops_a_source_that_sees_something_else(slanted):
    costs = torch.tensor([[0.1, 0.2, 1.6], [0.15, 0.3, 1.5], [0.3, 0.5, 1.7]]).view(3, 3, 1)  # [C,S,N]
    wt = PM.view_weights(costs, good=0.8, bad=1.2, beta=0.3)
    assert wt[2, 0] == 0 and wt[0, 0] > wt[1, 0] > 0
    # end to end: one source replaced by noise; with view selection the plane is still recovered
    g, K, E, gt = slanted["gray"].clone(), slanted["K"], slanted["E"], slanted["depth"][0]
    g[2] = torch.rand(g[2].shape, generator=torch.Generator().manual_seed(3))
    start, nrm = _start(gt)
    after = _rel(PM.refine(g, K, E, start, nrm, ClassicConf(pm_iters=3, pm_perturb=4))["depth"], gt)
    assert float((after < 0.01).float().mean()) > 0.8


def test_half_resolution_planes_carry_exactly_to_full_resolution(slanted):
    K, gt, n = slanted["K"][0], slanted["depth"][0], slanted["normal"]
    low = gt[::2, ::2]
    up = PM.upsample_planes(low, n.view(3, 1, 1).expand(3, *low.shape), K, 2, (H, W))
    rel = _rel(up, gt)
    assert float(rel.max()) < 1e-4  # each pixel evaluates its low-res pixel's plane on its own ray
    nearest = low.repeat_interleave(2, 0).repeat_interleave(2, 1)  # what a plain upsampling gives
    assert float(_rel(nearest, gt).mean()) > 100 * float(rel.mean()) + 1e-4
    assert math.isfinite(float(up.sum()))


def test_c_window_cost_matches_the_torch_path(slanted, monkeypatch):
    """pm_kernels.c computes plane_cost's figures (to float rounding), invalid centres included."""
    from pipelines.depth.classic import native

    if native.lib() is None:
        pytest.skip("no C compiler: only the torch path exists here")
    g, K, E, d = slanted["gray"], slanted["K"], slanted["E"], slanted["depth"][0]
    idx = torch.arange(H * W)[::3]
    col = PM._Colour(idx, g, K, E, PM._window(5, 2), 0.05, 5.0, 1e-4)
    gen = torch.Generator().manual_seed(7)
    n = torch.nn.functional.normalize(torch.randn(3, len(idx), generator=gen) * 0.4
                                      + torch.tensor([0.0, 0.0, -1.0]).view(3, 1), dim=0)
    depth = d.reshape(-1)[idx] * (1 + 0.3 * (torch.rand(len(idx), generator=gen) - 0.5))
    depth[::50] = 0  # no depth: cost 2 on both paths
    torch_c = PM.plane_cost(col, g[1:], depth, n, use_native=False)
    c_c = PM.plane_cost(col, g[1:], depth, n)
    assert torch.equal(torch_c == 2, c_c == 2) and bool((torch_c == 2).any())
    assert float((torch_c - c_c).abs().max()) < 5e-3 and float((torch_c - c_c).abs().mean()) < 1e-4
    # whole refinement: the same planes win (a near tie may flip a handful of pixels)
    start, nrm = _start(d)
    conf = ClassicConf(pm_iters=2, pm_perturb=4)
    a = PM.refine(g, K, E, start, nrm, conf)["depth"]
    monkeypatch.setenv("GOMVS_NATIVE", "0")
    native.reset()
    try:
        b = PM.refine(g, K, E, start, nrm, conf)["depth"]
    finally:
        monkeypatch.undo()
        native.reset()
    assert float(((a - b).abs() / d.clamp(min=1e-6) < 1e-4).float().mean()) > 0.98


def test_a_source_no_pixel_may_use_is_as_if_it_were_not_there(slanted):
    """refine(use=...) (ClassicConf.extra_vis): a source masked out at every pixel takes no part in the
    view weights nor the plain mean, so the result is that of the same views without it (up to the
    summation order of the weighted means)."""
    g, K, E, gt = slanted["gray"].clone(), slanted["K"], slanted["E"], slanted["depth"][0]
    g[2] = torch.rand(g[2].shape, generator=torch.Generator().manual_seed(3))
    start, nrm = _start(gt)
    conf = ClassicConf(pm_iters=2, pm_perturb=2)
    use = torch.ones(4, H, W, dtype=torch.bool)
    use[1] = False  # source 1 is view 2, the noise
    masked = PM.refine(g, K, E, start, nrm, conf, use=use)["depth"]
    keep = [0, 1, 3, 4]
    dropped = PM.refine(g[keep], K[keep], E[keep], start, nrm, conf)["depth"]
    # measured: 99.2 % of the pixels within 1e-5 of depth, the same 72.2 % within 1 % of GT on both;
    # with the noise source unmasked only 34 % are that close
    close = lambda a, b: float(((a - b).abs() <= 1e-5 * gt).float().mean())  # noqa: E731
    assert close(masked, dropped) > 0.98
    within = lambda d: float((_rel(d, gt) < 0.01).float().mean())  # noqa: E731
    assert abs(within(masked) - within(dropped)) < 0.005
    assert close(PM.refine(g, K, E, start, nrm, conf)["depth"], dropped) < 0.8
