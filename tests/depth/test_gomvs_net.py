"""GoMVS network: golden conformance with the official release, checkpoint errors, batching, GCP."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from pipelines.depth.gomvs_net import GoMVS, gcp, load_gomvs, stage_projections
from pipelines.depth.gomvs_net.checkpoint import check_state_dict
from pipelines.errors import GomvsError


def _same_depth(a, b):
    return np.abs(a - b) <= 1e-4 * np.abs(b)


@pytest.fixture(scope="module")
def golden_run(golden_inprocess):
    return golden_inprocess  # tests/conftest.py: shared with the CLI conformance test


def test_golden_conformance(golden_run):
    res, out, _ = golden_run
    # Stage-1 probability volume within 1e-4 (golden/README.md).
    p1 = res["stage1"]["prob_volume"][0].numpy()
    assert np.abs(p1 - out["stage1.prob_volume"]).max() <= 1e-4
    for s in (1, 2, 3):
        k = f"stage{s}"
        same = _same_depth(res[k]["depth"][0].numpy(), out[f"{k}.depth"])
        assert same.mean() >= 0.995, (k, same.mean())
        conf = res[k]["photometric_confidence"][0].numpy()
        assert np.abs(conf - out[f"{k}.photometric_confidence"])[same].max() <= 1e-4
        # The per-pixel hypotheses of the cascade (no clamping, full-res grid resized).
        np.testing.assert_allclose(res[k]["depth_values"][0].numpy(), out[f"{k}.depth_values"], rtol=1e-5)


def test_bf16_keeps_golden_depth_at_98_percent(shared_dir, golden_run):
    """bf16 (AMX GEMMs) keeps the first, the last up-conv and the logits layer in float32
    (model.BF16_FLOAT32_LAYERS): the golden vector's stage-3 depth stays the official one at >= 98 %
    of pixels (issue #17's bf16 target; measured 99.1 %; with only the logits layer in float32 97.0 %)."""
    _, out, args = golden_run
    m = load_gomvs(shared_dir / "reference" / "golden" / "gomvs_random.ckpt")
    fp32 = {n: p.clone() for n, p in m.named_parameters()}
    m.configure(channels_last=True, dtype=torch.bfloat16)
    for s, reg in enumerate(m.cost_regularization):
        for layer in ("conv0", "conv11", "prob"):  # float32, the checkpoint's own weights (not bf16-rounded)
            w = getattr(reg, layer).conv3d.weight
            assert w.dtype == torch.float32 and torch.equal(w, fp32[f"cost_regularization.{s}.{layer}.conv3d.weight"])
        assert reg.conv9.conv3d.weight.dtype == torch.bfloat16 and m.feature.out1.weight.dtype == torch.bfloat16
    with torch.inference_mode():
        res = m(*args)
    same = _same_depth(res["stage3"]["depth"][0].numpy(), out["stage3.depth"]).mean()
    assert same >= 0.98, same


def test_stage_projections_match_golden(golden_run):
    _, _, (imgs, proj, _, _) = golden_run
    p3 = proj["stage3"]
    sp = stage_projections(p3[:, :, 0], p3[:, :, 1, :3, :3])
    for s in (1, 2, 3):
        torch.testing.assert_close(sp[f"stage{s}"][:, :, :, :3, :3], proj[f"stage{s}"][:, :, :, :3, :3])


def test_checkpoint_mismatch_is_one_line(shared_dir, tmp_path):
    g = shared_dir / "reference" / "golden"
    sd = torch.load(g / "gomvs_random.ckpt", map_location="cpu", weights_only=True)["model"]
    model = GoMVS()
    bad = dict(sd)
    bad.pop("cost_regularization.1.conv5.bn.running_var")
    with pytest.raises(GomvsError) as e:
        check_state_dict(model, bad, "x.ckpt")
    assert "'cost_regularization.1.conv5.bn.running_var'" in str(e.value) and "\n" not in str(e.value)
    bad = dict(sd)
    bad["feature.out2.weight"] = torch.zeros(16, 32, 1, 1)
    path = tmp_path / "bad.ckpt"
    torch.save({"model": bad}, path)
    with pytest.raises(GomvsError, match=r"'feature\.out2\.weight' has shape \(16, 32, 1, 1\), expected \(16, 32, 3, 3\)"):
        load_gomvs(path)
    bad = dict(sd)
    bad["extra.weight"] = torch.zeros(1)
    with pytest.raises(GomvsError, match="unexpected key 'extra.weight'"):
        check_state_dict(model, bad, "x.ckpt")
    path.write_bytes(b"not a checkpoint")
    with pytest.raises(GomvsError, match="not a readable PyTorch checkpoint"):
        load_gomvs(path)


def _synthetic_batch(b=2, v=3, h=32, w=64, seed=0):
    """Random images and a small camera rig looking at z ~ 4: inputs for batching/impl tests."""
    gen = torch.Generator().manual_seed(seed)
    imgs = torch.rand(b, v, 3, h, w, generator=gen)
    K = torch.tensor([[80.0, 0, w / 2], [0, 80.0, h / 2], [0, 0, 1]])
    ext = torch.eye(4).repeat(b, v, 1, 1)
    ext[:, :, 0, 3] = torch.linspace(-0.3, 0.3, v)[None] + 0.05 * torch.arange(b)[:, None]
    normal = F.normalize(torch.randn(b, 3, h, w, generator=gen) + torch.tensor([0, 0, -2.0]).view(1, 3, 1, 1), dim=1)
    dv = torch.stack([torch.arange(192) * 0.02 + 2.5 + 0.1 * i for i in range(b)])
    return imgs, stage_projections(ext, K.expand(b, v, 3, 3)), dv, normal


@pytest.fixture(scope="module")
def random_model():
    torch.manual_seed(0)
    m = GoMVS().eval()
    # Non-trivial BN statistics and a sharper last layer (as the golden vector does), so WTA is decisive.
    for mod in m.modules():
        if isinstance(mod, torch.nn.modules.batchnorm._BatchNorm):
            mod.running_mean.uniform_(-0.2, 0.2)
            mod.running_var.uniform_(0.5, 1.5)
    for reg in m.cost_regularization:
        reg.prob.conv3d.weight.data *= 40
    return m


def test_batch_two_equals_two_single_runs(random_model):
    imgs, proj, dv, normal = _synthetic_batch()
    with torch.inference_mode():
        both = random_model(imgs, proj, dv, normal)
        for i in range(2):
            one = random_model(imgs[i:i + 1], {k: p[i:i + 1] for k, p in proj.items()}, dv[i:i + 1], normal[i:i + 1])
            for s in ("stage1", "stage2", "stage3"):
                torch.testing.assert_close(both[s]["prob_volume"][i], one[s]["prob_volume"][0], atol=1e-5, rtol=0)
                assert (both[s]["depth"][i] == one[s]["depth"][0]).float().mean() >= 0.999


def test_banded_low_memory_equals_reference_impl(random_model):
    imgs, proj, dv, normal = _synthetic_batch(b=1)
    with torch.inference_mode():
        ref = random_model.configure(impl="reference", max_elems=None)(imgs, proj, dv, normal)
        low = random_model.configure(impl="banded", max_elems=100_000)(imgs, proj, dv, normal)
    random_model.configure()
    for s in ("stage1", "stage2", "stage3"):
        torch.testing.assert_close(low[s]["prob_volume"], ref[s]["prob_volume"], atol=1e-5, rtol=0)
        assert (low[s]["depth"] == ref[s]["depth"]).float().mean() >= 0.999


@pytest.mark.parametrize("stride", [1, 2])
@pytest.mark.parametrize("inverse", [False, True])
def test_gcp_gather_and_bands_equal_official_formulation(stride, inverse):
    torch.manual_seed(1)
    b, c, d, h, w = 2, 3, 8, 12, 14
    x = torch.randn(b, c, d, h, w)
    base = torch.rand(b, 1, h, w) * 2 + 5
    k = torch.arange(d).view(1, d, 1, 1)
    hyp = 1 / (1 / base - 0.004 * k) if inverse else base + (torch.rand(b, 1, h, w) * 0.3 + 0.05) * k
    n = torch.randn(b, 3, h, w)
    n[:, 2] = -n[:, 2].abs() - 0.5
    K = torch.tensor([[20.0, 0, 7], [0, 20, 6], [0, 0, 1]]).expand(b, 3, 3)
    ref = gcp.gcp_sample_reference(x, hyp, n, K, stride, inverse)
    assert ref.shape == (b, c * 9, d, (h - 1) // stride + 1, (w - 1) // stride + 1)
    assert (ref != 0).float().mean() > 0.3  # the test exercises real samples, not zero padding
    torch.testing.assert_close(gcp.gcp_sample(x, hyp, n, K, stride, inverse), ref, atol=1e-5, rtol=0)
    weight = torch.randn(5, c * 9, 3, 1, 1)
    want = F.conv3d(ref, weight, padding=(1, 0, 0))
    for budget in (None, 2000):  # whole volume, and bands of a couple of rows
        got = gcp.gcp_conv(x, hyp, n, K, weight, stride, inverse, max_elems=budget, channels_last=False)
        torch.testing.assert_close(got, want, atol=1e-4, rtol=1e-5)


def test_depth_ratio_is_the_plane_depth_ratio():
    """For a plane n.X = c, rho_j = depth(neighbour j) / depth(centre) exactly."""
    h, w = 9, 11
    K = torch.tensor([[[30.0, 0, 5.2], [0, 28.0, 3.9], [0, 0, 1]]])
    n = F.normalize(torch.tensor([0.3, -0.2, -1.0]), dim=0)
    ys, xs = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32), indexing="ij")
    rays = torch.stack([(xs - 5.2) / 30.0, (ys - 3.9) / 28.0, torch.ones_like(xs)])
    depth = -4.0 / (n.view(3, 1, 1) * rays).sum(0)  # n.X = -4 -> z = -4 / (n . ray)
    rho = gcp.depth_ratio(n.view(1, 3, 1, 1).expand(1, 3, h, w), K)[0]  # [9,h,w]
    pad = F.pad(depth[None, None], (1, 1, 1, 1), mode="replicate")[0, 0]
    for j in range(9):
        dy, dx = divmod(j, 3)
        torch.testing.assert_close(rho[j], pad[dy:dy + h, dx:dx + w] / depth, rtol=1e-5, atol=0)


def test_inverse_index_is_exact_for_inverse_hypotheses():
    """Fronto-parallel normals (rho = 1) and a shared inverse-uniform list: the propagated depth IS
    hypothesis k, so its index must be k; the linear formula (the official) misses it."""
    h, w, d = 6, 7, 8
    inv = 1 / 2.0 - 0.04 * torch.arange(d, dtype=torch.float32)
    hyp = (1 / inv).view(1, d, 1, 1).expand(1, d, h, w)
    ratio = torch.ones(1, 9, h, w)
    k = torch.arange(d, dtype=torch.float32).view(1, d, 1, 1, 1)
    torch.testing.assert_close(gcp.gcp_index(hyp, ratio, inverse=True), k.expand(1, d, 9, h, w), atol=1e-4, rtol=0)
    assert (gcp.gcp_index(hyp, ratio, inverse=False) - k).abs().max() > 0.3


def test_bf16_channels_last_agrees_with_fp32(random_model):
    imgs, proj, dv, normal = _synthetic_batch(b=1)
    with torch.inference_mode():
        ref = random_model.configure(dtype=torch.float32)(imgs, proj, dv, normal)
        fast = random_model.configure(channels_last=True, dtype=torch.bfloat16)(imgs, proj, dv, normal)
    random_model.configure(dtype=torch.float32)
    step = (ref["stage3"]["depth_values"][0, 1] - ref["stage3"]["depth_values"][0, 0]).abs()
    err = (fast["depth"] - ref["depth"]).abs()
    assert fast["depth"].dtype == torch.float32
    # bf16 flips near-ties of random weights; most pixels stay within one final hypothesis step.
    assert (err <= step + 1e-6).float().mean() >= 0.8


@pytest.mark.parametrize("inverse", [False, True])
def test_next_stage_grid_in_chunks_equals_the_whole_grid(inverse, monkeypatch):
    """next_stage_hypotheses builds the full-resolution grid in chunks of GRID_CHUNK elements (their
    pages reused by the heap); every chunking gives the whole grid's values bit for bit, and so do
    the uneven last chunks (32 hypotheses, 3 per chunk)."""
    from pipelines.depth.gomvs_net import model as model_mod

    g = torch.Generator().manual_seed(0)
    prev = torch.rand(2, 8, 12, generator=g) * 3 + 2
    interval, inv_interval = torch.tensor([0.05, 0.08], dtype=torch.float64), torch.tensor([0.002, 0.003],
                                                                                           dtype=torch.float64)
    args = (prev, 32, 1.0, interval, (32, 48), 2, inverse, inv_interval)
    whole = model_mod.next_stage_hypotheses(*args, max_elems=None)
    for cap in (2 * 32 * 48 * 3, 1, 10**9):
        monkeypatch.setattr(model_mod, "GRID_CHUNK", cap)
        assert torch.equal(model_mod.next_stage_hypotheses(*args, max_elems=64 << 20), whole), cap
    assert whole.shape == (2, 32, 16, 24) and bool(torch.all(whole[:, 1:] > whole[:, :-1]))  # near to far


def test_inverse_depth_cascade_runs_and_stays_inverse_uniform():
    torch.manual_seed(0)
    m = GoMVS(inverse_depth=True).eval().configure()
    imgs, proj, dv, normal = _synthetic_batch(b=1)
    with torch.inference_mode():
        res = m(imgs, proj, dv, normal)
    for s in ("stage1", "stage2", "stage3"):
        hyp = res[s]["depth_values"][0]
        inv_step = (1 / hyp[1:] - 1 / hyp[:-1])
        # Uniform in 1/d per pixel (the GCP index assumes exactly this), near to far, positive depth.
        torch.testing.assert_close(inv_step, inv_step[:1].expand_as(inv_step), atol=1e-5, rtol=1e-3)
        assert (hyp > 0).all() and (inv_step < 0).all()
        assert torch.isfinite(res[s]["depth"]).all()


def _pose(tx, ang, K):
    p = torch.zeros(1, 2, 4, 4)
    c, s = float(np.cos(ang)), float(np.sin(ang))
    p[0, 0] = torch.tensor([[c, 0, -s, tx], [0, 1, 0, 0], [s, 0, c, 0], [0, 0, 0, 1.0]])
    p[0, 1, :3, :3] = K
    return p


@pytest.mark.parametrize("c", [8, 12, 32])
def test_native_warp_similarity_equals_grid_sample(c):
    """The fused C warp + correlation (no grad) equals grid_sample + mean (the torch path, with grad
    enabled), incl. points behind the source camera and samples outside the image. C = 8, 32: the
    vector form (56 px: three 16-pixel blocks and one of 8); C = 12: the scalar form."""
    from pipelines.depth.gomvs_net import model as M
    from pipelines.depth.gomvs_net import native

    if native.lib() is None:
        pytest.skip("no C compiler")
    g = torch.Generator().manual_seed(0)
    src, ref = torch.rand(1, c, 40, 56, generator=g), torch.rand(1, c, 40, 56, generator=g)
    K = torch.tensor([[50.0, 0, 28], [0, 50, 20], [0, 0, 1]])
    hyp = torch.linspace(0.5, 4, 6).view(1, 6, 1, 1) + 0.3 * torch.rand(1, 1, 40, 56, generator=g)
    hyp[0, 0, :3] = -1.0
    want = M._homo_warp_similarity(src, ref, _pose(0.4, 0.2, K), _pose(0.0, 0.0, K), hyp, None)
    assert (want == 0).float().mean() > 0.05  # some samples fall outside / behind
    with torch.no_grad():
        got = M._homo_warp_similarity(src, ref, _pose(0.4, 0.2, K), _pose(0.0, 0.0, K), hyp, None)
    torch.testing.assert_close(got, want, atol=1e-6, rtol=0)


def test_native_warp_cost_of_all_sources_equals_per_source_sum(random_model):
    """Stages 2-3 on CPU warp all sources and take their weighted mean in one C pass: the same cost as
    the per-source grid_sample similarities summed by _matching_cost (grad on: the torch path)."""
    from pipelines.depth.gomvs_net import native

    if native.lib() is None:
        pytest.skip("no C compiler")
    g = torch.Generator().manual_seed(3)
    h, w, c, d = 24, 36, 16, 5
    K = torch.tensor([[30.0, 0, 18], [0, 30, 12], [0, 0, 1]])
    feats = [torch.rand(1, c, h, w, generator=g) for _ in range(4)]
    proj = torch.stack([_pose(0.0, 0.0, K), _pose(0.3, 0.1, K), _pose(-0.5, -0.2, K), _pose(0.2, 0.6, K)], 1)
    hyp = torch.linspace(0.5, 3, d).view(1, d, 1, 1) + 0.2 * torch.rand(1, 1, h, w, generator=g)
    hyp[0, :, :2] = -0.5  # behind the sources
    weights = [torch.rand(1, 1, h, w, generator=g) for _ in range(3)]
    want, _ = random_model._matching_cost(feats, proj, hyp, weights)
    with torch.no_grad():
        got, wv = random_model._matching_cost(feats, proj, hyp, weights)
    assert wv is weights and got.shape == (1, 1, d, h, w)
    torch.testing.assert_close(got, want.detach(), atol=1e-6, rtol=0)



@pytest.mark.parametrize("c", [8, 12, 32])
def test_native_warp_reads_bf16_features_as_their_float32_copies(c, random_model):
    """bf16 features go to the C warping as they are (no float32 copies): similarities (stage 1) and
    the weighted cost of all sources (stages 2-3) equal those of the features' float32 copies bit
    for bit; C = 8, 32 the vector form, 12 the scalar one. _matching_cost passes bf16 features
    straight through (a float32 copy of the reference would no longer be made)."""
    from pipelines.depth.gomvs_net import model as M
    from pipelines.depth.gomvs_net import native

    if native.lib() is None:
        pytest.skip("no C compiler")
    g = torch.Generator().manual_seed(4)
    h, w, d = 20, 37, 4
    K = torch.tensor([[30.0, 0, 18], [0, 30, 10], [0, 0, 1]])
    feats = [torch.randn(1, c, h, w, generator=g).bfloat16().contiguous(memory_format=torch.channels_last)
             for _ in range(3)]
    proj = torch.stack([_pose(0.0, 0.0, K), _pose(0.3, 0.1, K), _pose(-0.5, -0.2, K)], 1)
    hyp = torch.linspace(0.5, 3, d).view(1, d, 1, 1) + 0.2 * torch.rand(1, 1, h, w, generator=g)
    hyp[0, :, :2] = -0.5  # behind the sources
    weights = [torch.rand(1, 1, h, w, generator=g) for _ in range(2)]
    f32 = [f.float() for f in feats]
    with torch.inference_mode():
        sims = M.warp_cost_native(feats[1:], feats[0], [proj[:, 1], proj[:, 2]], proj[:, 0], hyp, None)
        want = M.warp_cost_native(f32[1:], f32[0], [proj[:, 1], proj[:, 2]], proj[:, 0], hyp, None)
        assert torch.equal(sims, want) and (want != 0).float().mean() > 0.5
        cost, _ = random_model._matching_cost(feats, proj, hyp, weights)
        want_cost, _ = random_model._matching_cost(f32, proj, hyp, weights)
        assert cost.dtype == torch.float32 and torch.equal(cost, want_cost)
        _, vw = random_model._matching_cost(feats, proj, hyp, None)  # stage 1: per-source similarities
        _, want_vw = random_model._matching_cost(f32, proj, hyp, None)
    assert all(torch.equal(a, b) for a, b in zip(vw, want_vw))

def test_pixelwise_net_eval_equals_official_layers(random_model):
    """The per-voxel view-weight net (eval, C loop on CPU) equals conv3d -> BN -> ReLU ... -> max.
    99 pixels: six 16-pixel vector blocks and a remainder of 3 (the C path takes the max before the
    sigmoid, once per pixel)."""
    p = random_model.DepthNet.pixel_wise_net
    sim = torch.randn(2, 1, 7, 9, 11, generator=torch.Generator().manual_seed(1)) * 0.3
    with torch.inference_mode():
        want = torch.sigmoid(p.conv2(p.conv1(p.conv0(sim))).squeeze(1)).max(1, keepdim=True)[0]
        got = p(sim)
    assert got.shape == (2, 1, 9, 11)
    torch.testing.assert_close(got, want, atol=1e-6, rtol=0)


def test_fused_fpn_tail_equals_the_release_layers():
    """Eval fp32 on CPU, stage 3's out3(inner2(c0) + up2(intra)) runs as composed + polyphase convs;
    it equals the layers one by one, the image border (where inner2's bias meets out3's zero
    padding) included, and follows a weight change (the composed weights are cached)."""
    torch.manual_seed(4)
    f = GoMVS().eval().feature
    with torch.no_grad():
        f.inner2.bias.uniform_(-1, 1)  # a bias large enough that a wrong border shows
    x = torch.rand(2, 3, 64, 96)
    for _ in range(2):
        with torch.inference_mode():
            f.fused_tail = False
            want = f(x)["stage3"]
            f.fused_tail = True
            got = f(x)["stage3"]
        assert f._tail_cache is not None and got.shape == want.shape == (2, 8, 64, 96)
        torch.testing.assert_close(got, want, atol=1e-5 * float(want.abs().max()), rtol=0)
        with torch.no_grad():
            f.out3.weight.mul_(-0.5)
