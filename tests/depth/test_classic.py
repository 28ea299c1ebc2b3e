"""Training-free depth (pipelines.depth.classic): accuracy on analytic textured planes with exact GT,
GCP vs the fronto-parallel ablation, textureless confidence, the GCP operator vs the network's,
and the backend interface. Tiny scenes (160x120, 5 views): the whole file runs in seconds."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from planes import look_at, render_planes  # noqa: E402  (tests/ is on the pythonpath)

from pipelines.depth.classic import ClassicConf, estimate, make_backend, predict
from pipelines.depth.classic import cost as C
from pipelines.depth.classic.propagate import gcp_neighbours
from pipelines.errors import GomvsError

# ----------------------------------------------------------------------------- analytic scenes
# Textured planes with exact GT (tests/planes.py).

def slanted_plane_scene(size=(160, 120), views=5, seed=0, slant_deg=60.0, baseline=0.6,
                        textureless=False):
    """A plane at ~4 units slanted by slant_deg about the x axis, seen by `views` cameras on a
    horizontal line (reference in the middle). Returns a dict with imgs, extrinsics, intrinsics,
    depth_range, gt depth [H,W] of the reference, flat mask."""
    W, H = size
    f = 0.9 * W
    K = np.array([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1.0]])
    s = np.deg2rad(slant_deg)
    n = np.array([0.0, np.sin(s), -np.cos(s)])  # tilts the plane so depth grows up the image
    planes = [(n, n @ np.array([0.0, 0.0, 4.0]))]
    offs = np.linspace(-baseline, baseline, views)
    order = [views // 2] + [i for i in range(views) if i != views // 2]
    Es = [look_at([offs[i], 0.1 * ((i % 2) - 0.5), 0.0], [offs[i] * 0.3, 0.0, 4.0]) for i in order]
    disc = ((np.array([0.0, 0.0, 4.0]), 0.45) if textureless else None)
    imgs, depth, flat = render_planes(planes, K, Es, size, seed=seed, textureless_disc=disc)
    gt = depth[0]
    return {"imgs": imgs, "extrinsics": np.stack(Es).astype(np.float32),
            "intrinsics": np.repeat(K[None], views, 0).astype(np.float32),
            "depth_range": (float(gt[gt > 0].min() * 0.6), float(gt.max() * 1.6)),
            "gt": gt, "flat": flat[0]}


# ----------------------------------------------------------------------------- tests
# 160x120 is too small for the default 1/4-resolution first stage (a 40x30 image); the tests use
# the same method with a two-stage cascade (1/2, full). The default cascade is measured at 640x480
# by benchmarks/bench_depth.py.
TINY = dict(passes=1, factors=(2, 1), ndepths=(64, 8), range_steps=(2.0,), windows=(5, 5), dilations=((1, 2, 4), (1, 2)))


def run(scene, **opts):
    conf = ClassicConf(**{**TINY, **opts})
    out = estimate(torch.tensor(scene["imgs"]), torch.tensor(scene["extrinsics"]),
                   torch.tensor(scene["intrinsics"]), scene["depth_range"], conf)
    return out["depth"].numpy(), out["confidence"].numpy(), out, conf


def rel_error(depth, gt):
    return np.abs(depth - gt) / np.where(gt > 0, gt, 1.0)


@pytest.fixture(scope="module")
def slanted():
    return slanted_plane_scene(size=(160, 120), views=5, slant_deg=50.0, seed=3)


@pytest.fixture(scope="module")
def slanted_results(slanted):
    return run(slanted), run(slanted, gcp=False)


def test_shapes_and_confidence_range(slanted, slanted_results):
    depth, conf, out, _ = slanted_results[0]
    assert depth.shape == conf.shape == slanted["gt"].shape
    assert len(out["confidence_stages"]) == 2
    assert all(c.shape == depth.shape for c in out["confidence_stages"])
    assert np.isfinite(depth).all() and (depth > 0).all()
    assert conf.min() >= 0.0 and conf.max() <= 1.0
    assert conf.max() > 0.5  # a well-textured plane must be matched with confidence


def test_slanted_plane_accuracy(slanted, slanted_results):
    depth, conf, _, c = slanted_results[0]
    gt = slanted["gt"]
    sel = (gt > 0) & (conf > c.fusion_thresh)
    rel = rel_error(depth, gt)[sel]
    # 160x120 with ~10-20 px disparity: 0.5 % of depth is ~0.1 px.
    assert sel.mean() > 0.5, f"confident coverage {sel.mean():.2f}"
    assert np.median(rel) < 0.005, f"median rel error {np.median(rel):.4f}"
    assert (rel < 0.01).mean() > 0.8, f"within 1%: {(rel < 0.01).mean():.2f}"


def test_gcp_beats_fronto_parallel_on_slanted_plane(slanted, slanted_results):
    gt = slanted["gt"]
    m = gt > 0
    (d_gcp, *_), (d_fp, *_) = slanted_results
    in1_gcp = (rel_error(d_gcp, gt)[m] < 0.01).mean()
    in1_fp = (rel_error(d_fp, gt)[m] < 0.01).mean()
    assert in1_gcp > in1_fp + 0.05, f"GCP {in1_gcp:.3f} vs fronto-parallel {in1_fp:.3f}"
    assert np.median(rel_error(d_gcp, gt)[m]) < 0.7 * np.median(rel_error(d_fp, gt)[m])


def test_textureless_region_gets_low_confidence():
    scene = slanted_plane_scene(size=(160, 120), views=5, slant_deg=20.0, seed=5, textureless=True)
    depth, conf, _, c = run(scene)
    flat = scene["flat"]
    assert flat.sum() > 500
    above = (conf[flat] > c.fusion_thresh).mean()
    assert above < 0.35, f"{above:.2f} of the textureless disc is above the fusion threshold"
    textured = (scene["gt"] > 0) & ~flat
    assert (conf[textured] > c.fusion_thresh).mean() > above + 0.3


def test_noise_floor_matches_weak_texture_of_a_clean_image():
    """ClassicConf.var_floor_sigma: a plane whose texture std is ~0.004 (under sqrt(var_floor) = 0.01),
    8-bit quantised, no other noise. The fixed floor scores it ~0 at every depth; the floor at the
    image's own noise (quantisation) matches it. With noise of 0.02 added the floor stays var_floor."""
    from pipelines.depth.classic.mvs import noise_floored

    scene = slanted_plane_scene(size=(160, 120), views=5, slant_deg=30.0, seed=0)
    imgs = scene["imgs"]
    weak = (np.round((0.5 + (imgs - imgs.mean()) * 0.05) * 255) / 255).astype(np.float32)
    sample = {**scene, "imgs": weak}
    gt = scene["gt"]
    m = gt > 0
    within = {}
    for k in (0.0, 1.0):
        d = predict(sample, ClassicConf(var_floor_sigma=k))["depth"].numpy()
        within[k] = float((rel_error(d, gt)[m] < 0.01).mean())
    assert within[1.0] > 0.85 and within[0.0] < 0.5, within
    assert noise_floored(sample, ClassicConf(var_floor_sigma=1.0)).var_floor < 2e-6  # (1 x 0.0011)^2
    noisy = np.clip(weak + np.random.default_rng(0).normal(0, 0.02, weak.shape), 0, 1).astype(np.float32)
    assert noise_floored({**scene, "imgs": noisy}, ClassicConf(var_floor_sigma=1.0)).var_floor == 1e-4


def test_gcp_neighbours_equal_network_operator():
    gcp = pytest.importorskip("pipelines.depth.gomvs_net.gcp")
    torch.manual_seed(0)
    D, h, w = 8, 14, 18
    K = torch.tensor([[25.0, 0, 8.5], [0, 25.0, 6.5], [0, 0, 1]])
    normal = torch.nn.functional.normalize(torch.randn(3, h, w) * 0.4 + torch.tensor([0, 0, -1.0]).view(3, 1, 1), dim=0)
    x = torch.randn(D, h, w)
    base = torch.rand(1, h, w) * 2 + 3
    step = torch.rand(1, h, w) * 0.05 + 0.02
    for inverse in (False, True):
        if inverse:
            hyp = 1.0 / (1.0 / base + torch.arange(D).view(D, 1, 1) * step * 0.01)
        else:
            hyp = base + torch.arange(D).view(D, 1, 1) * step
        ref = gcp.gcp_sample(x[None, None], hyp[None], normal[None], K[None], 1, inverse)[0]
        ones = gcp.gcp_sample(torch.ones(1, 1, D, h, w), hyp[None], normal[None], K[None], 1, inverse)[0]
        for j, (_, _, val, wt) in enumerate(gcp_neighbours(x, hyp, normal, K, 1, inverse)):
            assert torch.allclose(val, ref[j], atol=5e-3), (inverse, j, (val - ref[j]).abs().max())
            assert torch.allclose(wt, ones[j], atol=2e-3), (inverse, j)


def test_gcp_follows_exact_plane_at_dilation():
    """A cost that peaks exactly at a slanted plane's depth keeps its peak there after dilated GCP
    passes with the plane's normal, while fronto-parallel aggregation smears it off the plane."""
    from pipelines.depth.classic.propagate import aggregate

    h, w, D = 40, 48, 16
    K = torch.tensor([[40.0, 0, 23.5], [0, 40.0, 19.5], [0, 0, 1]])
    n = torch.nn.functional.normalize(torch.tensor([0.0, 0.8, -0.6]), dim=0)
    ray = C.pixel_rays(K, h, w)
    gt = 4.0 / -(n.view(3, 1, 1) * ray).sum(0)  # plane n.X = -4 -> depth per pixel
    hyp = torch.linspace(gt.min().item() * 0.9, gt.max().item() * 1.1, D).view(D, 1, 1).expand(D, h, w)
    step = (hyp[1] - hyp[0])[0, 0]
    cost = torch.exp(-((hyp - gt) / step) ** 2)  # peak at the plane, one-step wide
    gray = torch.zeros(1, h, w)
    normal = n.view(3, 1, 1).expand(3, h, w).contiguous()
    err = {}
    for name, nrm in (("gcp", normal), ("fp", None)):
        agg = aggregate(cost, hyp, nrm, K, gray, (1, 2, 4), 0.1, shared=True)
        err[name] = (hyp.gather(0, agg.argmax(0)[None])[0] - gt).abs().mean() / step
    assert err["gcp"] < 0.3, err
    assert err["fp"] > err["gcp"] + 0.2, err


def test_downsample_keeps_integer_pixel_convention():
    x = torch.arange(64, dtype=torch.float32).view(1, 1, 1, 64).expand(1, 1, 16, 64)
    low = C.downsample(x, 4)
    assert low.shape[-1] == 16
    # Low-res pixel i samples full-res pixel 4i (interior: exact for a linear ramp).
    assert torch.allclose(low[0, 0, 3, 1:-1], 4.0 * torch.arange(1, 15, dtype=torch.float32))


def test_best_k_mean_ignores_unseen_sources():
    sim = torch.tensor([0.9, -1.0, 0.5, 0.7]).view(4, 1, 1, 1)
    assert torch.allclose(C.best_k_mean(sim, 2), torch.tensor(0.8))
    only_one = torch.tensor([-1.0, -1.0, 0.6, -1.0]).view(4, 1, 1, 1)
    assert torch.allclose(C.best_k_mean(only_one, 2), torch.tensor(0.6))


def test_backend_interface_and_options(slanted):
    class DepthConf:  # the fields pipelines.depth passes (depth_interface.md)
        method_options = {**TINY, "ndepths": [48, 8]}

    backend = make_backend(DepthConf(), torch.device("cpu"))
    assert backend.conf.ndepths == (48, 8)
    H, W = slanted["gt"].shape
    sample = {"imgs": torch.tensor(slanted["imgs"]), "extrinsics": torch.tensor(slanted["extrinsics"]),
              "intrinsics": torch.tensor(slanted["intrinsics"]), "depth_range": slanted["depth_range"],
              "normal": None, "view_id": 0, "valid_hw": (H - 8, W - 16)}
    out = backend(sample)
    assert set(out) == {"depth", "confidence", "confidence_stages"}
    assert out["depth"].shape == (H, W)
    assert (out["confidence"][H - 8:] == 0).all() and (out["confidence"][:, W - 16:] == 0).all()

    DepthConf.method_options = {"no_such_knob": 1}
    with pytest.raises(GomvsError, match="no_such_knob"):
        make_backend(DepthConf(), torch.device("cpu"))
    with pytest.raises(GomvsError, match="depth range"):
        predict({**sample, "depth_range": (0.0, 1.0)})
    with pytest.raises(GomvsError):
        ClassicConf(factors=(4, 2), ndepths=(48, 12, 6))


def test_given_normal_map_is_used(slanted):
    """With the exact normal map, GCP is at least as accurate as with depth-derived normals."""
    from pipelines.io import pixel_rays

    K = slanted["intrinsics"][0]
    E = slanted["extrinsics"][0]
    s = np.deg2rad(50.0)
    n_world = np.array([0.0, np.sin(s), -np.cos(s)])
    n_cam = (E[:3, :3] @ n_world).astype(np.float32)
    H, W = slanted["gt"].shape
    normal = np.broadcast_to(n_cam.reshape(3, 1, 1), (3, H, W)).copy()
    assert ((normal * pixel_rays(K, H, W)).sum(0) < 0).all()  # facing the camera
    out = estimate(torch.tensor(slanted["imgs"]), torch.tensor(slanted["extrinsics"]),
                   torch.tensor(slanted["intrinsics"]), slanted["depth_range"], ClassicConf(**TINY),
                   normal=torch.tensor(normal))
    gt = slanted["gt"]
    in1 = (rel_error(out["depth"].numpy(), gt)[gt > 0] < 0.01).mean()
    assert in1 > 0.9, in1
