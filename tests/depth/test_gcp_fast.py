"""The fast GoConv3D core (pipelines/depth/gomvs_net/gcp_fast.py) against the official formulation.

Reference = gcp.gcp_sample_reference (one 5-D grid_sample, gomvs.md 1.7) + F.conv3d; tolerance 1e-5
absolute in fp32 (only the summation order differs).
"""

import os
import platform
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

from pipelines.depth.gomvs_net import gcp, gcp_fast, native
from pipelines.depth.gomvs_net.layers import GcpOptions, GoConv3D, GoUpConv3D


def _inputs(b=2, c=3, d=7, h=11, w=13, inverse=False, seed=0):
    """Random volume and geometry; per-pixel hypothesis offsets and slanted normals push many
    propagated hypotheses outside the neighbour's range (zero-padding fade and clamping)."""
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(b, c, d, h, w, generator=g)
    base = torch.rand(b, 1, h, w, generator=g) * 2 + 5
    k = torch.arange(d).view(1, d, 1, 1)
    if inverse:
        hyp = 1 / (1 / base - 0.004 * k)
    else:
        hyp = base + (torch.rand(b, 1, h, w, generator=g) * 0.3 + 0.05) * k
    n = torch.randn(b, 3, h, w, generator=g)
    n[:, 2] = -n[:, 2].abs() - 0.3
    n[0, :, 2, 3] = 0.0  # a degenerate normal: ratio falls back to 1
    K = torch.tensor([[20.0, 0, 6.5], [0, 21, 5.5], [0, 0, 1]]).expand(b, 3, 3)
    return x, hyp, n, K


def _weight(co, c, seed=1):
    """Aggregation weight at the usual init scale (outputs O(1), so 1e-5 absolute is ~10 ulp)."""
    g = torch.Generator().manual_seed(seed)
    return torch.randn(co, c * 9, 3, 1, 1, generator=g) / (27 * c) ** 0.5


def _index_range(x, hyp, n, K, stride, inverse):
    idx = gcp.gcp_index(hyp, gcp.depth_ratio(n, K, stride), stride, inverse)
    return ((idx < 0) | (idx > x.shape[2] - 1)).float().mean().item()


@pytest.mark.parametrize("stride", [1, 2])
@pytest.mark.parametrize("inverse", [False, True])
@pytest.mark.parametrize("max_elems", [None, 3000])  # one band / bands of one output row
def test_fast_conv_equals_reference(stride, inverse, max_elems):
    x, hyp, n, K = _inputs(inverse=inverse)
    out_of_range = _index_range(x, hyp, n, K, stride, inverse)
    assert 0.05 < out_of_range < 0.95  # both in-range samples and zero-padded ones are exercised
    weight = _weight(5, x.shape[1])
    want = F.conv3d(gcp.gcp_sample_reference(x, hyp, n, K, stride, inverse), weight, padding=(1, 0, 0))
    got = gcp_fast.to_logical(gcp_fast.gcp_conv_fast(x, hyp, n, K, weight, stride, inverse, max_elems))
    assert got.shape == want.shape
    torch.testing.assert_close(got, want, atol=1e-5, rtol=0)


def test_fast_conv_accepts_strided_input():
    """Inputs in any layout (e.g. the pixel-major view the previous fast layer returns)."""
    x, hyp, n, K = _inputs(b=1)
    weight = _weight(4, x.shape[1])
    want = F.conv3d(gcp.gcp_sample_reference(x, hyp, n, K), weight, padding=(1, 0, 0))
    x_pm = gcp_fast.to_logical(gcp_fast.to_pixel_major(x).contiguous())
    got = gcp_fast.to_logical(gcp_fast.gcp_conv_fast(x_pm, hyp, n, K, weight))
    torch.testing.assert_close(got, want, atol=1e-5, rtol=0)


@pytest.mark.parametrize("up", [False, True])
def test_layers_fast_equal_reference(up):
    """GoConv3D (stride 2, BN, ReLU) and GoUpConv3D (pixel shuffle) through the module API."""
    torch.manual_seed(3)
    x, hyp, n, K = _inputs(b=2, c=4, h=10, w=12)
    layer = GoUpConv3D(4, 3) if up else GoConv3D(4, 6, stride=2)
    with torch.no_grad():
        layer.bn.running_mean.uniform_(-0.5, 0.5)
        layer.bn.running_var.uniform_(0.5, 2.0)
        layer.bn.weight.uniform_(0.5, 1.5)
        layer.bn.bias.uniform_(-0.2, 0.2)
    layer.eval()
    with torch.inference_mode():
        layer.opts = GcpOptions(impl="reference", max_elems=None)
        want = layer(x, hyp, n, K)
        layer.opts = GcpOptions(impl="banded", max_elems=2000)
        got = layer(x, hyp, n, K)
    assert got.shape == want.shape == ((2, 3, 7, 20, 24) if up else (2, 6, 7, 5, 6))
    torch.testing.assert_close(got, want, atol=1e-5, rtol=0)


@pytest.mark.parametrize("stride", [1, 2])
def test_fast_conv_gradients_equal_reference(stride):
    """Training goes through the fast path too: gradients w.r.t. the volume and the weight match."""
    x, hyp, n, K = _inputs(b=1, c=2, d=5, h=8, w=9)
    grads = []
    for fast in (False, True):
        xv = x.clone().requires_grad_(True)
        wv = _weight(3, 2).requires_grad_(True)
        if fast:
            y = gcp_fast.to_logical(gcp_fast.gcp_conv_fast(xv, hyp, n, K, wv, stride, max_elems=500))
        else:
            y = F.conv3d(gcp.gcp_sample_reference(xv, hyp, n, K, stride), wv, padding=(1, 0, 0))
        (y * torch.linspace(-1, 1, y.numel()).view_as(y)).sum().backward()
        grads.append((xv.grad, wv.grad))
    torch.testing.assert_close(grads[1][0], grads[0][0], atol=1e-5, rtol=0)
    torch.testing.assert_close(grads[1][1], grads[0][1], atol=1e-5, rtol=1e-5)


needs_native = pytest.mark.skipif(native.lib() is None, reason="no C compiler: the torch path runs instead")


@needs_native
@pytest.mark.parametrize("stride", [1, 2])
@pytest.mark.parametrize("inverse", [False, True])
@pytest.mark.parametrize("max_elems", [None, 3000])
# (C, C_out): a GEMM layer, and the thin layers the gather multiplies itself (C = 1, C_out = 1;
# C = 8 -> 1 is the U-Net's logits layer, 72 products per output summed in 16 partial sums; C = 1 -> 12
# takes the one-channel gather into a GEMM; C = 16 takes the masked-load gather of 8k channels).
@pytest.mark.parametrize("c, co", [(3, 5), (16, 5), (1, 8), (8, 1), (1, 1), (1, 12)])
def test_native_conv_equals_reference(stride, inverse, max_elems, c, co):
    """The C gather + epilogue (native/gcp_kernels.c), one band and bands of one row, several workers."""
    x, hyp, n, K = _inputs(c=c, inverse=inverse)
    weight = _weight(co, c)
    want = F.conv3d(gcp.gcp_sample_reference(x, hyp, n, K, stride, inverse), weight, padding=(1, 0, 0))
    with torch.inference_mode():
        got = gcp_fast.to_logical(gcp_fast.gcp_conv_native(x, hyp, n, K, weight, stride, inverse, max_elems))
    torch.testing.assert_close(got, want, atol=1e-5, rtol=0)


@needs_native
@pytest.mark.parametrize("stride", [1, 2])
@pytest.mark.parametrize("c, co", [(8, 1), (1, 8)])
def test_native_thin_layers_in_vector_lanes_equal_reference(stride, c, co):
    """The thin layers' products 8 depth rows at a time, one per vector lane (D = 13: one group of
    8 and 5 rows in the per-row form), equal the official formulation, and every row is the same
    to the last bit whatever the band split."""
    x, hyp, n, K = _inputs(c=c, d=13)
    weight = _weight(co, c)
    want = F.conv3d(gcp.gcp_sample_reference(x, hyp, n, K, stride), weight, padding=(1, 0, 0))
    with torch.inference_mode():
        got = gcp_fast.to_logical(gcp_fast.gcp_conv_native(x, hyp, n, K, weight, stride))
        rows = gcp_fast.to_logical(gcp_fast.gcp_conv_native(x, hyp, n, K, weight, stride, max_elems=1))
    torch.testing.assert_close(got, want, atol=1e-5, rtol=0)
    assert torch.equal(got, rows)


@needs_native
def test_per_layer_profile_names_every_unet_layer_and_splits_its_cpu():
    """The benchmark's per-layer profile: one entry per U-Net layer (its name, input D and size),
    whose gather / GEMM / epilogue CPU adds up to the layer's CPU, GEMM FLOPs only where a GEMM ran."""
    from pipelines.depth.gomvs_net import profile
    from pipelines.depth.gomvs_net.layers import GCACostRegNet

    torch.manual_seed(0)
    net = GCACostRegNet().eval()
    x, hyp, n, K = _inputs(b=1, c=1, d=6, h=16, w=24)
    with torch.inference_mode():
        profile.start()
        net(x, hyp, n, K)
        profile.stop()
    layers = profile.layers()
    names = ["conv0", "conv1", "conv2", "conv3", "conv4", "conv5", "conv6", "conv7", "conv9", "conv11", "prob"]
    assert sorted(k.split()[0] for k in layers) == sorted(names)
    assert "conv0 D6 24x16" in layers and "conv7 D6 3x2" in layers
    for name, v in layers.items():
        assert v["cpu_seconds"] > 0
        split = v["gather_cpu"] + v["gemm_cpu"] + v["epilogue_cpu"]
        assert split == pytest.approx(v["cpu_seconds"], rel=1e-6, abs=1e-9)
        assert (v["flops"] == 0) == name.startswith(("conv0", "prob"))  # the thin layers multiply in the gather
    assert profile.layers() == layers  # kept until the next run stops
    profile.start()
    profile.stop()
    assert profile.layers() == {}


@needs_native
def test_native_epilogue_bn_relu_shuffle_skip_and_bf16():
    """BN affine + ReLU + pixel shuffle + skip addition fused in the epilogue equal the torch ops;
    a bf16 layer (bf16 GEMM; float32 gather and output) stays within bf16 rounding of float32."""
    x, hyp, n, K = _inputs(b=1, c=4)
    weight = _weight(12, 4)
    g = torch.Generator().manual_seed(5)
    scale, shift = torch.rand(12, generator=g) + 0.5, torch.randn(12, generator=g)
    with torch.inference_mode():
        y = gcp_fast.gcp_conv_fast(x, hyp, n, K, weight, scale=scale, shift=shift, relu=True)
        want = gcp_fast.pixel_shuffle_pixel_major(y)
        res = torch.randn(want.shape, generator=g)
        got = gcp_fast.gcp_conv_native(x, hyp, n, K, weight, scale=scale, shift=shift, relu=True, shuffle=True, res=res)
        torch.testing.assert_close(got, want + res, atol=1e-5, rtol=0)
        # The U-Net's skips: the sum written over the skip's own storage, same values.
        res2 = res.clone()
        over = gcp_fast.gcp_conv_native(x, hyp, n, K, weight, scale=scale, shift=shift, relu=True, shuffle=True,
                                        res=res2, res_inplace=True)
        assert over.data_ptr() == res2.data_ptr() and torch.equal(over, got)
        assert (want == 0).float().mean() > 0.2  # the ReLU clipped something
        low = gcp_fast.gcp_conv_native(x, hyp, n, K, weight.bfloat16(), scale=scale, shift=shift, relu=True)
    assert low.dtype == torch.float32
    torch.testing.assert_close(low, y, atol=0.05 * y.abs().max().item(), rtol=0)



@pytest.mark.skipif(native.lib() is None, reason="needs the C kernels")
def test_native_conv_refuses_a_buffer_of_the_wrong_shape():
    """The C kernel writes through out's (and reads through res's) pointer, so a buffer or skip that
    does not match the output is an error (a real check: python -O removes asserts), not a write
    past its end; the right buffer is written in place."""
    x, hyp, n, K = _inputs(b=1, c=2)
    weight = _weight(3, 2)
    with torch.inference_mode():
        want = gcp_fast.gcp_conv_native(x, hyp, n, K, weight)
        for bad in (torch.empty(1, 11, 13, 7, 2), torch.empty(1, 11, 12, 7, 3), torch.empty(1, 11, 13, 7, 3).double(),
                    torch.empty(1, 11, 7, 13, 3).transpose(2, 3)):
            with pytest.raises(ValueError, match="output buffer"):
                gcp_fast.gcp_conv_native(x, hyp, n, K, weight, out=bad)
        with pytest.raises(ValueError, match="skip volume"):
            gcp_fast.gcp_conv_native(x, hyp, n, K, weight, res=torch.zeros(1, 11, 13, 6, 3))
        buf = torch.full((1, 11, 13, 7, 3), float("nan"))
        got = gcp_fast.gcp_conv_native(x, hyp, n, K, weight, out=buf)
    assert got.data_ptr() == buf.data_ptr() and torch.equal(got, want)


@pytest.mark.skipif(native.lib() is None, reason="needs the C kernels")
def test_band_workers_give_the_same_volume(monkeypatch):
    """GOMVS_BAND_WORKERS (workers per layer) changes who computes each band, never its values: 1, 2
    and 3 workers, in the C layer driver and in the Python band loop (GOMVS_BAND_DRIVER=python, which
    starts its 3 workers), give the layer output bit for bit; an unusable value falls back to the
    default: torch's thread count, one more when those threads are all the cores."""
    x, hyp, n, K = _inputs(b=2, c=4, d=6, h=17, w=13)
    weight = _weight(8, 4)
    outs = []
    for driver in ("c", "python"):
        monkeypatch.setenv("GOMVS_BAND_DRIVER", driver)
        assert gcp_fast.band_driver() == driver
        for v in ("1", "2", "3"):
            monkeypatch.setenv("GOMVS_BAND_WORKERS", v)
            assert gcp_fast.band_workers() == int(v)
            with torch.inference_mode():  # 2-element band budget: one output row per band, 34 bands
                outs.append(gcp_fast.gcp_conv_native(x, hyp, n, K, weight, max_elems=2))
    assert gcp_fast._POOL is not None and gcp_fast._POOL._max_workers >= 3
    assert all(torch.equal(o, outs[0]) for o in outs[1:])
    t = torch.get_num_threads()
    for bad in ("0", "-2", "many"):
        monkeypatch.setenv("GOMVS_BAND_WORKERS", bad)
        monkeypatch.setattr(os, "sched_getaffinity", lambda pid: set(range(t)), raising=False)
        assert gcp_fast.band_workers() == (t + 1 if t >= 2 else t)  # every core: one more
        monkeypatch.setattr(os, "sched_getaffinity", lambda pid: set(range(t + 4)), raising=False)
        assert gcp_fast.band_workers() == t  # cores to spare: none more


@pytest.mark.skipif(native.lib() is None or native.sgemm() is None, reason="needs the C kernels and torch's sgemm")
def test_c_layer_driver_gives_the_python_loops_bits(monkeypatch):
    """A whole U-Net in eval mode (GEMM and direct layers, strides, BN + ReLU, up-convs with their
    pixel shuffle and skips written in place, several bands per layer): the C layer driver
    (gcp_layer: torch's sgemm called per task from C) gives the Python band loop's logits bit for
    bit, also with tasks of a few pixels that start and end inside output rows; with profiling on,
    each layer's CPU split adds up and its GEMM FLOPs are credited."""
    from pipelines.depth.gomvs_net import profile
    from pipelines.depth.gomvs_net.layers import GCACostRegNet

    torch.manual_seed(0)
    net = GCACostRegNet().eval()
    for m in net.modules():  # BN statistics away from the identity, so the epilogue's affine map matters
        if isinstance(m, torch.nn.BatchNorm3d):
            m.running_mean.uniform_(-0.2, 0.2)
            m.running_var.uniform_(0.5, 2.0)
    for m in net.modules():
        if isinstance(m, GoConv3D):
            m.opts = GcpOptions(max_elems=3000)
    x, hyp, n, K = _inputs(b=2, c=1, d=6, h=16, w=24)
    got = {}
    for driver, elems in (("python", None), ("c", None), ("c-short", 2500)):
        monkeypatch.setenv("GOMVS_BAND_DRIVER", driver.split("-")[0])
        if elems:  # 2500 // (9C) // D: 5 pixels per task of conv1 (8 channels, rows of 12), 1-2 elsewhere
            monkeypatch.setattr(gcp_fast, "TASK_ELEMS", elems)
        with torch.inference_mode():
            profile.start()
            got[driver] = net(x, hyp, n, K)
            profile.stop()
        layers = profile.layers()
        for name, v in layers.items():
            split = v["gather_cpu"] + v["gemm_cpu"] + v["epilogue_cpu"]
            assert split == pytest.approx(v["cpu_seconds"], rel=1e-6, abs=1e-9)
            assert (v["flops"] == 0) == name.startswith(("conv0", "prob"))
    assert got["c"].abs().max() > 0 and torch.equal(got["c"], got["python"])
    assert torch.equal(got["c-short"], got["python"])


def test_model_without_native_kernels_takes_the_torch_path(monkeypatch):
    """No compiler (or GOMVS_NATIVE=0): the banded layers fall back to the torch path, same result."""
    torch.manual_seed(3)
    x, hyp, n, K = _inputs(b=1, c=4, h=10, w=12)
    layer = GoConv3D(4, 6).eval()
    with torch.inference_mode():
        layer.opts = GcpOptions(impl="reference", max_elems=None)
        want = layer(x, hyp, n, K)
        monkeypatch.setattr(native, "lib", lambda: None)  # as lib() answers without a compiler
        assert not gcp_fast.native_applies(x, layer.conv3d.weight)
        layer.opts = GcpOptions(impl="banded", max_elems=2000)
        got = layer(x, hyp, n, K)
    torch.testing.assert_close(got, want, atol=1e-5, rtol=0)


@pytest.mark.skipif(not Path("/proc/self/statm").exists() or platform.libc_ver()[0] != "glibc",
                    reason="glibc heap policy, read through /proc")
def test_heap_policy_returns_freed_volumes_to_the_os():
    """gomvs_net.heap: with glibc's default (dynamic) threshold a freed 24 MB block, once a bigger one
    was freed, stays resident in the heap; with the policy set it is unmapped at once."""
    script = r'''
import os, sys
import torch
from pipelines.depth.gomvs_net import heap
def rss():
    return int(open("/proc/self/statm").read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
if sys.argv[1] == "1":
    assert heap.bound_heap() and not heap.bound_heap()  # set once per process
big = torch.ones(40 << 18); del big  # 40 MB: raises glibc's dynamic threshold to 32 MB
kept = []
for _ in range(4):  # 24 MB blocks, each filled and freed
    t = torch.ones(24 << 18); kept.append(t[:1].clone()); del t
print(rss())
'''
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[2]))
    out = {}
    for policy in ("0", "1"):
        p = subprocess.run([sys.executable, "-c", script, policy], env=env, capture_output=True, text=True, check=True)
        out[policy] = float(p.stdout.split()[-1])
    assert out["0"] - out["1"] > 15, out  # the 24 MB block stayed resident only without the policy


@pytest.mark.skipif(not Path("/proc/self/statm").exists() or platform.libc_ver()[0] != "glibc",
                    reason="glibc heap policy, read through /proc")
def test_heap_trim_returns_free_heap_pages():
    """gomvs_net.heap.trim: blocks under the mmap threshold come from the heap, where a freed block
    between live ones stays resident (it can neither merge with the heap's top nor be unmapped);
    trim hands its pages back."""
    script = r'''
import os
import torch
from pipelines.depth.gomvs_net import heap
def rss():
    return int(open("/proc/self/statm").read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
assert not heap.trim()  # nothing to do before the policy is set
assert heap.bound_heap()
blocks = [torch.ones(1 << 18) for _ in range(64)]  # 1 MB each (under the 4 MB threshold), written
del blocks[::2]  # every other one freed: 32 MB of holes between live blocks
before = rss()
heap.trim()
print(before, rss())
'''
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[2]))
    p = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, check=True)
    before, after = (float(x) for x in p.stdout.split()[-2:])
    assert before - after > 20, (before, after)  # most of the 32 MB of holes went back to the OS


@pytest.mark.skipif(not Path("/proc/self/statm").exists() or platform.libc_ver()[0] != "glibc",
                    reason="glibc heap policy, read through /proc")
def test_reuse_freed_reuses_pages_then_returns_them():
    """gomvs_net.heap.reuse_freed: inside, an 8 MB block freed and allocated again reuses its pages
    (about one block's worth of minor faults for 12 rounds; with the policy alone each round faults
    in a fresh mmap); after it, the free pages are back with the OS."""
    script = r'''
import os, resource
import torch
from pipelines.depth.gomvs_net import heap
def rss():
    return int(open("/proc/self/statm").read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
def rounds():
    f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(12):
        t = torch.ones(2 << 20); del t  # 8 MB, written, freed
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0
assert heap.bound_heap()
plain = rounds()
base = rss()
with heap.reuse_freed():
    reused = rounds()
    held = rss()
after = rss()
print(plain, reused, held - base, after - base)
'''
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[2]))
    p = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, check=True)
    plain, reused, held, after = (float(x) for x in p.stdout.split()[-4:])
    page_faults_per_block = (8 << 20) / os.sysconf("SC_PAGE_SIZE")
    assert plain > 10 * page_faults_per_block, plain
    assert reused < 3 * page_faults_per_block, reused
    assert held > 6 and after < 2, (held, after)  # the freed block stayed resident only inside


def _unet_inputs(d=5, h=24, w=40):
    x, hyp, n, K = _inputs(b=1, c=1, d=d, h=h, w=w)
    return x, hyp, n, K


def _random_bn(net):
    g = torch.Generator().manual_seed(4)
    for m in net.modules():
        if isinstance(m, GoConv3D) and m.bn is not None:
            m.bn.running_mean.copy_(torch.rand(m.bn.num_features, generator=g) * 0.2 - 0.1)
            m.bn.running_var.copy_(torch.rand(m.bn.num_features, generator=g) + 0.5)


@needs_native
def test_unet_volumes_in_the_arena_give_the_same_logits(monkeypatch):
    """GCACostRegNet with an arena.VolumeArena (the encoder's volumes placed in one buffer, regions
    reused as volumes die) gives the logits bit for bit, twice over the same buffer, and the buffer
    is the c0 + conv1 + c2 volumes, i.e. what is live at the U-Net's peak. A slot that overlaps a
    live volume (c4 over t3, which conv4 reads) changes the result."""
    from pipelines.depth.gomvs_net import arena as arena_mod
    from pipelines.depth.gomvs_net.layers import GCACostRegNet

    torch.manual_seed(0)
    net = GCACostRegNet().eval()
    _random_bn(net)
    x, hyp, n, K = _unet_inputs()
    a = arena_mod.VolumeArena()
    with torch.inference_mode():
        want = net(x, hyp, n, K)
        got = net(x, hyp, n, K, a)
        again = net(x, hyp, n, K, a)
    assert torch.equal(got, want) and torch.equal(again, want)
    s = net.out_shapes(x)
    assert a._buf.numel() == sum(torch.Size(s[k]).numel() for k in ("c0", "t1", "c2"))
    assert got.data_ptr() != a._buf.data_ptr()  # the logits are not in the buffer

    import pipelines.depth.gomvs_net.layers as layers_mod

    def overlapping(arena, shapes):  # c4 placed over t3 (the layer that writes c4 reads t3)
        slots = arena_mod.unet_slots(arena, shapes)
        slots["c4"] = slots["t3"].reshape(-1)[:torch.Size(shapes["c4"]).numel()].view(shapes["c4"])
        return slots

    monkeypatch.setattr(layers_mod, "unet_slots", overlapping)
    with torch.inference_mode():
        bad = net(x, hyp, n, K, arena_mod.VolumeArena())
    assert not torch.equal(bad, want)


@pytest.mark.parametrize("h, w", [(24, 40), (20, 36), (9, 13)])
def test_unet_slots_never_overlap_two_live_volumes(h, w):
    """arena.unet_slots: every pair of volumes live at the same time occupies disjoint memory, also
    for sizes whose strided levels round up."""
    from pipelines.depth.gomvs_net import arena as arena_mod
    from pipelines.depth.gomvs_net.layers import GCACostRegNet

    net = GCACostRegNet()
    shapes = net.out_shapes(torch.empty(1, 1, 4, h, w))
    slots = arena_mod.unet_slots(arena_mod.VolumeArena(), shapes)

    def span(t):
        return t.data_ptr(), t.data_ptr() + t.numel() * t.element_size()

    # Layer by layer, what is live while it writes its output (its input, the skips, the output).
    live = [("c0",), ("c0", "t1"), ("c0", "t1", "c2"), ("c0", "c2", "t3"), ("c0", "c2", "t3", "c4"),
            ("c0", "c2", "c4", "t5"), ("c0", "c2", "c4", "t5", "x6"), ("c0", "c2", "c4", "x6")]
    for group in live:
        for i, p in enumerate(group):
            for q in group[i + 1:]:
                (a0, a1), (b0, b1) = span(slots[p]), span(slots[q])
                assert a1 <= b0 or b1 <= a0, (p, q, h, w)


@pytest.mark.skipif(not Path("/proc/self/statm").exists(), reason="RSS read through /proc")
def test_arena_discard_returns_a_dead_regions_pages():
    """VolumeArena.discard: the pages inside a dead region leave the resident set at once (so the
    U-Net's last layers hold what freeing its volumes held); the rest of the buffer is untouched."""
    from pipelines.depth.gomvs_net.arena import VolumeArena

    def rss():
        return int(open("/proc/self/statm").read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20

    a = VolumeArena()
    buf = a.flat(6 << 20)  # 24 MB
    buf.fill_(1.0)
    before = rss()
    a.discard(buf[1 << 20:5 << 20])  # 16 MB in the middle
    assert before - rss() > 12
    assert float(buf[: 1 << 20].sum()) == 1 << 20 and float(buf[5 << 20:].sum()) == 1 << 20
