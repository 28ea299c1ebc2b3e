"""Pass 2 of the training-free method (pipelines.depth.classic.geometric): the forward-backward
consistency count, the splat of a source's depth into the reference, and refine() recovering a
broken patch from its sources while its confidence drops depth no source agrees with. Analytic
textured planes with exact GT depth in every view (test_classic's renderer), 160x120, 5 views."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from planes import look_at, render_planes  # tests/planes.py

from pipelines.depth.classic import ClassicConf
from pipelines.depth.classic.geometric import (
    agreement,
    consistency,
    flat_windows,
    no_signal,
    noise_sigma,
    refine,
    signal_gate,
    splat,
    vote_confidence,
)


@pytest.fixture(scope="module")
def scene():
    """A slanted textured plane in front of a back wall (an occlusion edge), 5 cameras on an arc."""
    W, H = 160, 120
    f = 0.9 * W
    K = np.array([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1.0]])
    s = np.deg2rad(40.0)
    n0 = np.array([0.0, np.sin(s), -np.cos(s)])
    n1 = np.array([0.0, 0.0, -1.0])
    planes = [(n0, n0 @ np.array([0.0, 0.0, 4.0])), (n1, n1 @ np.array([0.0, 0.0, 5.5]))]
    xs = np.linspace(-0.6, 0.6, 5)
    order = [2, 0, 1, 3, 4]
    Es = [look_at([xs[i], 0.05 * (i % 2), 0.0], [0.0, 0.0, 4.5]) for i in order]
    imgs, depth, _ = render_planes(planes, K, Es, (W, H), seed=5)
    return {"imgs": torch.tensor(imgs), "K": torch.tensor(np.repeat(K[None], 5, 0), dtype=torch.float32),
            "E": torch.tensor(np.stack(Es), dtype=torch.float32), "depth": torch.tensor(depth)}


def test_consistency_counts_agreeing_sources(scene):
    d, K, E = scene["depth"], scene["K"], scene["E"]
    srcs = list(d[1:])
    right = consistency(d[:1], K, E, srcs, px=1.0, rel=0.01)[:, 0].sum(0)
    wrong = consistency(d[:1] * 1.03, K, E, srcs, px=1.0, rel=0.01)[:, 0].sum(0)
    assert right.float().mean() > 3.0  # of 4 sources; a few pixels fall outside a source or behind the edge
    assert (right >= 2).float().mean() > 0.95
    assert (wrong == 0).float().mean() > 0.99  # 3 % off is never "the same surface"
    none = consistency(d[:1], K, E, [None, None, None, None], px=1.0, rel=0.01)
    assert int(none.sum()) == 0


def test_splat_carries_a_source_depth_into_the_reference(scene):
    d, K, E = scene["depth"], scene["K"], scene["E"]
    H, W = d.shape[-2:]
    s = splat(d[1], K[1], E[1], K[0], E[0], H, W)
    both = (s > 0) & (d[0] > 0)
    assert both.float().mean() > 0.85
    rel = ((s - d[0]).abs() / d[0])[both]
    assert (rel < 0.005).float().mean() > 0.93  # off only at the occlusion edge and half-pixel slants
    assert torch.equal(s, splat(d[1], K[1], E[1], K[0], E[0], H, W))  # deterministic (amin z-buffer)


def test_refine_recovers_a_broken_patch_and_confidence_means_agreement(scene):
    d, K, E = scene["depth"], scene["K"], scene["E"]
    gen = torch.Generator().manual_seed(0)
    broken = d[0].clone()
    patch = (slice(30, 80), slice(40, 110))
    broken[patch] = broken[patch] * (1 + 0.3 * (torch.rand(broken[patch].shape, generator=gen) - 0.5))
    conf = ClassicConf(windows=(5, 5, 5))
    out = refine(scene["imgs"], K, E, broken, list(d[1:]), conf)
    rel = (out["depth"] - d[0]).abs() / d[0]
    assert (rel[patch] < 0.01).float().mean() > 0.9  # the sources' depths won back the patch
    assert (rel < 0.01).float().mean() > 0.95
    assert (out["confidence"][patch] >= 0.5).float().mean() > 0.9
    again = refine(scene["imgs"], K, E, broken, list(d[1:]), conf)
    assert torch.equal(out["depth"], again["depth"]) and torch.equal(out["confidence"], again["confidence"])
    # Sources that disagree with the reference and with each other (each off by its own 15-25 %, more
    # than a pixel of parallax in every source): no depth gets a vote, so no confidence, although the
    # reference's own depth is right and photometrically perfect; a source's own proposal does not
    # vote for itself.
    liar = refine(scene["imgs"], K, E, d[0], [x * s for x, s in zip(d[1:], (0.8, 0.85, 1.15, 1.25))], conf)
    assert (liar["confidence"] == 0).float().mean() > 0.98
    # Off by 5-7 %: strictly (1 % of depth) nobody agrees. The two sources nearest the reference see
    # that as under a pixel of parallax (pixel votes, half a vote each); counting strict votes only
    # (geo_pixel_vote 0) gives no confidence at all.
    near = [x * s for x, s in zip(d[1:], (0.93, 0.95, 1.05, 1.07))]
    strict_only = refine(scene["imgs"], K, E, d[0], near, ClassicConf(windows=(5, 5, 5), geo_pixel_vote=0.0))
    assert (strict_only["confidence"] == 0).float().mean() > 0.98
    graded = refine(scene["imgs"], K, E, d[0], near, conf)
    assert graded["confidence"].max() <= 0.5 + 1e-6  # never more than two half votes
    assert (graded["confidence"] > 0).float().mean() > 0.2


def test_pixel_votes_follow_each_source_parallax(scene):
    """agreement(): a strict vote needs 1 px and 1 % of depth; a pixel vote only the pixel. Scaling
    every source's depth by 4 % keeps the round trip within a pixel where the baseline is short
    (0.3 m at 4 m, 160 px wide: ~0.5 px) but not 1 % of depth; at 20 % no source is within a pixel."""
    d, K, E = scene["depth"], scene["K"], scene["E"]
    strict, pixel = agreement(d[0], K, E, list(d[1:]), 1.0, 0.01)
    assert (strict.float().mean((1, 2)) > 0.9).all() and torch.equal(strict & pixel, strict)
    strict, pixel = agreement(d[0], K, E, [x * 1.04 for x in d[1:]], 1.0, 0.01)
    assert int(strict.sum()) == 0
    share = pixel.float().mean((1, 2))
    assert share.max() > 0.9, share
    strict, pixel = agreement(d[0], K, E, [x * 1.2 for x in d[1:]], 1.0, 0.01)
    assert int(pixel.sum()) == 0
    # confidence: a strict vote counts 1, a pixel-only vote its weight; need 2 for full confidence
    s = torch.tensor([[[True]], [[False]], [[False]]])
    p = torch.tensor([[[True]], [[True]], [[False]]])
    assert float(vote_confidence(s, p, 2, 0.5)) == pytest.approx(0.75)
    assert float(vote_confidence(s, p, 2, 0.0)) == pytest.approx(0.5)
    assert float(vote_confidence(p, p, 2, 0.5)) == pytest.approx(1.0)


def test_clipped_pixels_get_no_confidence_beside_texture(scene):
    """A saturated region (a white background beside an object) whose border windows still hold
    the neighbours' texture: the clipped pixels themselves get no confidence, textured ones keep it."""
    d, K, E = scene["depth"], scene["K"], scene["E"]
    imgs = scene["imgs"].clone()
    imgs[0, :, 40:80, 60:100] = 1.0
    gray = imgs[:1].float().mean(1, keepdim=True)
    sig = no_signal(gray, 5)
    flat = flat_windows(gray, 5)
    assert sig[40:80, 60:100].all()
    assert not flat[40:80, 60].any()  # the border column: a textured window, but clipped itself
    out = refine(imgs, K, E, d[0], list(d[1:]), ClassicConf(windows=(5, 5, 5)))
    assert (out["confidence"][40:80, 60:100] == 0).all()
    outside = torch.ones_like(sig)
    outside[36:84, 56:104] = False
    assert (out["confidence"][outside] >= 0.5).float().mean() > 0.9


def test_flat_windows_get_confidence_only_from_strict_votes(scene):
    """flat_votes: a window without texture (uniform, not clipped) keeps the confidence of a depth
    that enough views confirm strictly; 0 is the rule before (never); a clipped pixel never gets any,
    and a flat pixel with fewer strict votes than asked gets none."""
    d, K, E = scene["depth"], scene["K"], scene["E"]
    imgs = scene["imgs"].clone()
    imgs[0, :, 30:70, 20:60] = 0.5  # flat, not clipped
    imgs[0, :, 40:80, 100:140] = 1.0  # clipped
    gray = imgs[:1].float().mean(1, keepdim=True)
    assert flat_windows(gray, 5)[34:66, 24:56].all()
    flat_in, clip_in = (slice(34, 66), slice(24, 56)), (slice(40, 80), slice(100, 140))
    old = refine(imgs, K, E, d[0], list(d[1:]), ClassicConf(windows=(5, 5, 5), flat_votes=0))
    new = refine(imgs, K, E, d[0], list(d[1:]), ClassicConf(windows=(5, 5, 5), flat_votes=2))
    assert (old["confidence"][flat_in] == 0).all()
    assert (new["confidence"][flat_in] >= 0.5).float().mean() > 0.9  # the sources' exact depth agrees
    assert (new["confidence"][clip_in] == 0).all()
    assert torch.equal(old["confidence"][~new["flat"]], new["confidence"][~new["flat"]])
    c = torch.ones(2, 2)
    strict = torch.tensor([[[True, True], [False, True]], [[True, False], [False, True]]])  # [S=2,2,2]
    flat = torch.tensor([[True, True], [True, False]])
    clipped = torch.tensor([[False, False], [False, True]])
    got = signal_gate(c, strict, flat, clipped, 2)
    assert got.tolist() == [[1.0, 0.0], [0.0, 0.0]]  # 2 votes kept; 1 and 0 votes dropped; clipped dropped
    assert signal_gate(c, strict, flat, clipped, 0).tolist() == [[0.0, 0.0], [0.0, 0.0]]


def test_flat_windows_are_relative_to_the_image_noise():
    """A window is flat when its spread is under the image's own noise: a clipped (saturated)
    background and a noise-only shaded wall are; a dark, low-contrast texture a few times above
    the noise is not, however dark. The noise estimate ignores smooth shading and texture edges
    (shading over a window is signal, not flatness)."""
    rng = np.random.default_rng(3)
    h, w = 120, 160
    y, x = np.mgrid[0:h, 0:w] / 160.0
    img = 0.4 + 0.2 * x + 0.1 * y  # smooth shading: not noise
    texture = rng.uniform(-1, 1, (h // 4 + 1, w // 4 + 1)).repeat(4, 0).repeat(4, 1)[:h, :w]
    dark = (slice(10, 60), slice(10, 70))
    img[dark] = 0.04 + 0.02 * texture[dark]  # dark, low contrast: std ~0.012
    img[65:, 5:80] = 0.5  # a uniform wall
    sigma = 0.004
    noisy = img + rng.normal(0, sigma, img.shape)
    noisy[70:, 90:] = 1.0  # saturated: clipped, no noise left
    gray = torch.tensor(noisy, dtype=torch.float32)[None, None]
    est = noise_sigma(gray)
    assert abs(est - sigma) < 0.25 * sigma, est
    flat = flat_windows(gray, 5).numpy()
    assert flat[72:, 92:].all()  # the clipped area, away from its border
    assert flat[dark][2:-2, 2:-2].mean() < 0.01  # dark texture keeps its windows
    wall = flat[67:-2, 7:78]  # noise only: about half of its windows' spread falls under sigma
    assert 0.3 < wall.mean() < 0.8, wall.mean()
    # Relative, not absolute: the same scene (unclipped) exposed half as bright, texture and noise
    # halved, gets the same flat windows.
    unclipped = torch.tensor(img + rng.normal(0, sigma, img.shape), dtype=torch.float32)[None, None]
    assert (flat_windows(unclipped * 0.5, 5) == flat_windows(unclipped, 5)).float().mean() > 0.98


def test_a_source_past_the_sweeps_scores_only_where_it_sees_the_candidate(scene):
    """extra_vis "confirm" and extra_margin (ClassicConf.sources > sweep_sources): a fourth source whose
    pass-1 depth is 20 % off everywhere (it saw another surface) and whose image is noise confirms no
    candidate, so it scores none and its splat never beats the others: pass 2 gives exactly what it
    gives without that source. With "all" its junk windows enter the candidates' best-k."""
    d, K, E = scene["depth"], scene["K"], scene["E"]
    gen = torch.Generator().manual_seed(0)
    broken = d[0].clone()
    patch = (slice(30, 80), slice(40, 110))
    broken[patch] = broken[patch] * (1 + 0.3 * (torch.rand(broken[patch].shape, generator=gen) - 0.5))
    imgs = scene["imgs"].clone()
    imgs[4] = torch.rand(imgs[4].shape, generator=gen)
    srcs = list(d[1:4]) + [d[4] * 1.2]
    conf = ClassicConf(windows=(5, 5, 5), sweep_sources=3, extra_vis="confirm", extra_margin=100.0)
    out = refine(imgs, K, E, broken, srcs, conf)
    without = refine(imgs[:4], K[:4], E[:4], broken, srcs[:3], ClassicConf(windows=(5, 5, 5)))
    # the same to rounding: with one more source the per-pixel sums may group their terms in another order
    # (an AVX2 machine: 11 of 19,200 pixels 1 ulp apart); the confidence, a vote count, is exact
    assert torch.allclose(out["depth"], without["depth"], rtol=1e-6, atol=0)
    assert torch.equal(out["confidence"], without["confidence"])
    assert int((out["choice"] == 4).sum()) == 0
    every = refine(imgs, K, E, broken, srcs, ClassicConf(windows=(5, 5, 5), sweep_sources=3))
    assert not torch.allclose(every["depth"], without["depth"], rtol=1e-3, atol=0)  # beyond rounding
