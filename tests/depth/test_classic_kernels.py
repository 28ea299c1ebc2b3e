"""The training-free method's C kernels (pipelines/depth/classic/*.c) against the torch paths they
replace, on inputs that exercise every border and layout case: the sweep's ZNCC and best-k mean,
the GCP aggregation and pass 2's round trips give the torch path's floats bit for bit, so the
depth maps are the same (PatchMatch's window cost agrees to rounding: test_classic_patchmatch)."""

from __future__ import annotations

import pytest
import torch

from pipelines.depth.classic import cost as C
from pipelines.depth.classic import native


@pytest.mark.parametrize("S,D,h,w,k", [(4, 5, 37, 53, 5), (3, 2, 20, 31, 9), (2, 3, 6, 7, 5), (1, 1, 4, 3, 3)])
def test_c_zncc_matches_the_torch_path(S, D, h, w, k):
    """zncc_kernels.c gives zncc_volume's ZNCC bit for bit: windows larger than the image, borders,
    a non-contiguous warp slice (as warp_sources returns it), invalid pixels and flat patches."""
    if native.zncc_lib() is None:
        pytest.skip("no C compiler: only the torch path exists here")
    gen = torch.Generator().manual_seed(S * 1000 + h)
    full = torch.rand(S, 2, D, h, w, generator=gen)
    full[:, :, :, : h // 2, : w // 2] = 0.5  # a flat patch: variance floor only
    warped = full[:, :1]  # [S,1,D,h,w], planes contiguous, sources strided
    assert S == 1 or not warped.is_contiguous()
    valid = torch.rand(S, D, h, w, generator=gen) > 0.2
    ref = torch.rand(1, 1, h, w, generator=gen)
    a = C.zncc_volume(ref, warped, valid, k, 1e-4, use_native=False)
    b = C.zncc_volume(ref, warped, valid, k, 1e-4)
    assert b.shape == (S, D, h, w)
    assert torch.equal(a, b)
    assert bool((b == -1)[~valid].all()) and bool((~valid).any()) and float(b[valid].abs().max()) <= 1.0


def test_c_round_trips_match_the_torch_path(monkeypatch):
    """geo_kernels.c gives consistency() and agreement() the torch path's votes, bit for bit, on a
    slanted plane before a wall (an occlusion edge) with right, slightly wrong and missing depths."""
    import numpy as np
    from planes import look_at, render_planes  # tests/planes.py

    from pipelines.depth.classic import geometric as G

    if native.geo_lib() is None:
        pytest.skip("no C compiler: only the torch path exists here")
    W, H = 96, 72
    f = 0.9 * W
    Kn = np.array([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1.0]])
    n0, n1 = np.array([0.0, np.sin(0.7), -np.cos(0.7)]), np.array([0.0, 0.0, -1.0])
    planes = [(n0, n0 @ np.array([0.0, 0.0, 4.0])), (n1, n1 @ np.array([0.0, 0.0, 5.5]))]
    Es = [look_at([x, 0.05 * i, 0.0], [0.0, 0.0, 4.5]) for i, x in enumerate((0.0, -0.6, 0.6, -0.3))]
    _, depth, _ = render_planes(planes, Kn, Es, (W, H), seed=5)
    d = torch.tensor(depth, dtype=torch.float32)
    K = torch.tensor(np.repeat(Kn[None], 4, 0), dtype=torch.float32)
    E = torch.tensor(np.stack(Es), dtype=torch.float32)
    gen = torch.Generator().manual_seed(2)
    noise = 1 + 0.02 * (torch.rand(3, H, W, generator=gen) - 0.5)  # about half within 1 %
    cand = torch.cat([d[:1], d[:1] * noise])
    cand[1, :5] = 0  # no candidate
    srcs = [d[1].clone(), None, d[3].clone()]
    srcs[0][::7] = 0  # holes in a source's map
    c_cons = G.consistency(cand, K, E, srcs, 1.0, 0.01)
    c_strict, c_pixel = G.agreement(cand[2], K, E, srcs, 1.0, 0.01)
    monkeypatch.setenv("GOMVS_NATIVE", "0")
    native.reset()
    try:
        t_cons = G.consistency(cand, K, E, srcs, 1.0, 0.01)
        t_strict, t_pixel = G.agreement(cand[2], K, E, srcs, 1.0, 0.01)
    finally:
        monkeypatch.undo()
        native.reset()
    assert torch.equal(c_cons, t_cons) and torch.equal(c_strict, t_strict) and torch.equal(c_pixel, t_pixel)
    share = t_cons[0].float().mean((1, 2))
    assert share[0] > 0.5 and 0.1 < share[2] < share[0]  # the right depth agrees, the noisy one less
    assert not bool(t_cons[1].any())  # the None source never votes
    assert bool((t_pixel & ~t_strict).any())  # some votes are within the pixel only


@pytest.mark.parametrize("inverse,with_normals,shared", [(True, False, True), (True, True, True), (False, True, False),
                                                        (False, False, False)])
def test_c_gcp_aggregation_matches_the_torch_path(monkeypatch, inverse, with_normals, shared):
    """gcp_kernels.c gives propagate.aggregate's volume bit for bit (the three cases the cascade runs: stage 1's
    fronto-parallel and normal-guided passes on a shared inverse-depth list, the finer stages'
    per-pixel lists), dilations 1, 2, 4 reaching past the borders."""
    from pipelines.depth.classic import propagate as P

    if native.gcp_lib() is None:
        pytest.skip("no C compiler: only the torch path exists here")
    D, h, w = (12, 19, 26) if shared else (5, 21, 17)
    gen = torch.Generator().manual_seed(D)
    K = torch.tensor([[0.9 * w, 0, (w - 1) / 2], [0, 0.9 * w, (h - 1) / 2], [0, 0, 1.0]])
    cost = torch.rand(D, h, w, generator=gen) * 2 - 1
    if shared:
        hyp = (1 / torch.linspace(1 / 2.0, 1 / 6.0, D)).view(D, 1, 1).expand(D, h, w)
    else:
        spread = 0.1 * (1 + torch.rand(h, w, generator=gen))
        hyp = 3 + torch.rand(h, w, generator=gen) + torch.linspace(-1, 1, D).view(D, 1, 1) * spread
    n = None
    if with_normals:
        tilt = torch.randn(3, h, w, generator=gen) * 0.4 + torch.tensor([0, 0, -1.0]).view(3, 1, 1)
        n = torch.nn.functional.normalize(tilt, dim=0)
    gray = torch.rand(1, h, w, generator=gen)
    c_out = P.aggregate(cost, hyp, n, K, gray, (1, 2, 4), 0.08, inverse, shared)
    monkeypatch.setenv("GOMVS_NATIVE", "0")
    native.reset()
    try:
        t_out = P.aggregate(cost, hyp, n, K, gray, (1, 2, 4), 0.08, inverse, shared)
    finally:
        monkeypatch.undo()
        native.reset()
    assert torch.equal(c_out, t_out)
    assert float(t_out.std()) > 0.05  # the volume is not trivially flat


@pytest.mark.parametrize("S,k", [(4, 2), (5, 4), (2, 2)])
def test_c_best_k_mean_matches_the_torch_path(monkeypatch, S, k):
    """zncc_kernels.c's best_k_mean: the mean of the k best sources over those that see the pixel,
    with ties, unseen sources (-1) and pixels no source sees."""
    if native.zncc_lib() is None:
        pytest.skip("no C compiler: only the torch path exists here")
    gen = torch.Generator().manual_seed(S)
    sim = torch.rand(S, 3, 11, 13, generator=gen) * 2 - 1
    sim[sim < -0.6] = -1.0
    sim[:, :, :2] = -1.0  # seen by no source
    sim[1, :, 4:6] = sim[0, :, 4:6]  # ties
    c_out = C.best_k_mean(sim, k)
    monkeypatch.setenv("GOMVS_NATIVE", "0")
    native.reset()
    try:
        t_out = C.best_k_mean(sim, k)
    finally:
        monkeypatch.undo()
        native.reset()
    if k == 2:  # the default: the same floats
        assert torch.equal(c_out, t_out)
    assert float((c_out - t_out).abs().max()) < 1e-6  # measured 6e-8 for k = 4 (torch's cumsum order)
    seen = (sim > -1).any(0)
    assert bool((t_out[~seen] == -1).all()) and bool((t_out[seen] > -1).all()) and bool((~seen).any())
