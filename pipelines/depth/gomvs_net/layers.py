"""GoMVS building blocks: FPN feature net, PixelwiseNet, GoConv3D / GoUpConv3D and the GCA U-Net.

Attribute names mirror the official release (reference/golden/state_dict.tsv) so that
``{"model": state_dict}`` checkpoints load with strict=True; topology per gomvs.md 1.1, 1.5, 1.6.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch import Tensor

from . import gcp, gcp_fast, native, profile
from .arena import unet_slots


@dataclass
class GcpOptions:
    """How GoConv3D evaluates GCP (results agree to float rounding)."""

    # "banded": cache-sized bands, pixel-major volumes, GEMM aggregation (gcp_fast; the default);
    # "gather": the earlier banded gather + conv3d (gcp.gcp_conv); "reference": official 5-D grid_sample.
    impl: str = "banded"
    max_elems: int | None = gcp.DEFAULT_MAX_ELEMS  # band budget of the 9x tensor, elements
    channels_last: bool = False  # "gather"/"reference": keep volumes channels_last_3d
    inverse: bool = False  # hypotheses uniform in inverse depth: GCP index in 1/d


# ------------------------------------------------------------------------------------ 2-D
class ConvBnReLU2d(nn.Module):
    """conv (no bias) + BN + ReLU; official name ``Conv2d`` with children ``conv`` and ``bn``."""

    def __init__(self, cin: int, cout: int, k: int, stride: int = 1, pad: int = 1):
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, k, stride=stride, padding=pad, bias=False)
        self.bn = nn.BatchNorm2d(cout, momentum=0.1)
        self.release_ops = False  # True: conv, BN, ReLU as three passes, as the release (GoMVS.configure)

    def forward(self, x: Tensor) -> Tensor:
        if (not self.release_ops and not self.training and x.device.type == "cpu" and self.bn.running_var is not None
                and self.conv.weight.dtype == torch.float32):
            # Eval BN folded into the convolution (weight * a, bias b): one pass and one full-resolution
            # map per layer less (the FPN's maps were half the forward's fresh pages); same values to
            # float rounding (~1e-7 relative). Not in bf16: the folded weights' bf16 rounding took
            # golden stage-3 agreement from 99.09 to 98.57 %.
            bn = self.bn
            a = bn.weight.float() / torch.sqrt(bn.running_var.float() + bn.eps)
            wt = self.conv.weight * a[:, None, None, None]
            b = bn.bias.float() - bn.running_mean.float() * a
            return F.relu_(F.conv2d(x, wt, b, self.conv.stride, self.conv.padding))
        return F.relu(self.bn(self.conv(x)), inplace=True)


def _add_up2(fine: Tensor, coarse: Tensor) -> Tensor:
    """fine + nearest 2x upsampling of coarse, [B,C,2h,2w]: the upsampling as a broadcast view added
    into fine's storage (same values as F.interpolate's nearest: source index = destination // 2, and
    a + b == b + a), so neither the upsampled map nor the sum is a new full-resolution tensor."""
    b, c, h, w = coarse.shape
    if fine.requires_grad:  # training: keep the autograd-friendly form
        return F.interpolate(coarse, scale_factor=2.0, mode="nearest") + fine
    fine.unflatten(3, (w, 2)).unflatten(2, (h, 2)).add_(coarse[:, :, :, None, :, None])
    return fine


class FeatureNet(nn.Module):
    """CasMVSNet-style FPN (base 8). imgs [B,3,H,W] -> {stage1 [B,32,H/4,W/4], stage2 [B,16,H/2,W/2],
    stage3 [B,8,H,W]}."""

    def __init__(self, base: int = 8):
        super().__init__()
        b = base
        self.conv0 = nn.Sequential(ConvBnReLU2d(3, b, 3), ConvBnReLU2d(b, b, 3))
        self.conv1 = nn.Sequential(ConvBnReLU2d(b, 2 * b, 5, 2, 2), ConvBnReLU2d(2 * b, 2 * b, 3),
                                   ConvBnReLU2d(2 * b, 2 * b, 3))
        self.conv2 = nn.Sequential(ConvBnReLU2d(2 * b, 4 * b, 5, 2, 2), ConvBnReLU2d(4 * b, 4 * b, 3),
                                   ConvBnReLU2d(4 * b, 4 * b, 3))
        self.out1 = nn.Conv2d(4 * b, 4 * b, 1, bias=False)
        self.inner1 = nn.Conv2d(2 * b, 4 * b, 1, bias=True)
        self.inner2 = nn.Conv2d(b, 4 * b, 1, bias=True)
        self.out2 = nn.Conv2d(4 * b, 2 * b, 3, padding=1, bias=False)
        self.out3 = nn.Conv2d(4 * b, b, 3, padding=1, bias=False)
        self.fused_tail = True  # eval fp32 on CPU: stage 3 by _tail_fused (GoMVS.configure sets it)
        self._tail_cache: tuple | None = None

    def forward(self, x: Tensor) -> dict[str, Tensor]:
        if x.device.type == "cpu":
            # oneDNN's channels-last convolutions are ~1.4x (fp32) to ~2.3x (bf16) faster here than
            # NCHW for these few-channel layers; outputs are channels-last views of the same shapes.
            x = x.contiguous(memory_format=torch.channels_last)
        c0 = self.conv0(x)
        c1 = self.conv1(c0)
        c2 = self.conv2(c1)
        out = {"stage1": self.out1(c2)}
        intra = _add_up2(self.inner1(c1), c2)
        out["stage2"] = self.out2(intra)
        if (self.fused_tail and not self.training and x.device.type == "cpu" and not torch.is_grad_enabled()
                and self.out3.weight.dtype == torch.float32):
            out["stage3"] = self._tail_fused(c0, intra)
        else:
            out["stage3"] = self.out3(_add_up2(self.inner2(c0), intra))
        return out

    def _tail_weights(self) -> tuple[Tensor, Tensor, Tensor]:
        """(out3 . inner2 [8,8,3,3], the polyphase out3 [4*8,32,3,3], inner2's bias through out3 with
        zero padding [1,8,3,3]: at the top / middle / bottom rows x left / middle / right columns) for
        _tail_fused; cached per weights (a few KB, whatever the image size)."""
        w3, w2, b2 = self.out3.weight, self.inner2.weight[:, :, 0, 0], self.inner2.bias
        key = (w3.data_ptr(), w3._version, w2.data_ptr(), self.inner2.weight._version, b2.data_ptr(), b2._version)
        if self._tail_cache is None or self._tail_cache[0] != key:
            composed = torch.einsum("ocyx,ci->oiyx", w3, w2).contiguous(memory_format=torch.channels_last)
            # Nearest 2x upsampling then a 3x3 conv = per output phase (a, b) a conv of the coarse map:
            # tap dy of phase a reads coarse row offset (a + dy) // 2, so taps that land on the same
            # coarse pixel add their weights (a 3x3 kernel with one unused row / column per phase).
            o, c = w3.shape[:2]
            poly = w3.new_zeros(o, 2, 2, c, 3, 3)
            for a in (0, 1):
                for b in (0, 1):
                    for dy in (-1, 0, 1):
                        for dx in (-1, 0, 1):
                            poly[:, a, b, :, (a + dy) // 2 + 1, (b + dx) // 2 + 1] += w3[:, :, dy + 1, dx + 1]
            poly = poly.reshape(o * 4, c, 3, 3).contiguous(memory_format=torch.channels_last)  # pixel_shuffle order
            # The bias map depends only on which taps fall outside the image: a 3x3 image has one
            # pixel of each of the nine kinds.
            table = F.conv2d(w3.new_ones(1, 1, 3, 3), torch.einsum("ocyx,c->oyx", w3, b2)[:, None], padding=1)
            self._tail_cache = (key, composed, poly, table)
        return self._tail_cache[1:]

    def _tail_fused(self, c0: Tensor, intra: Tensor) -> Tensor:
        """out3(inner2(c0) + up2(intra)) without the [B,32,H,W] sum: out3 is linear, so it is
        (out3 . inner2)(c0) + inner2's bias through out3 + out3(up2(intra)), the last as a
        polyphase conv at half resolution and a pixel shuffle. c0 [B,8,H,W], intra [B,32,H/2,W/2]
        -> [B,8,H,W]. Same values to float rounding (~1e-6 of the map's range); the two 32-channel
        full-resolution passes (inner2, out3: ~0.3 CPU-s of 0.6 in the FPN at 640x512, 5 views)
        become one 8-channel conv and a 32-channel one at a quarter of the pixels (~0.12 CPU-s)."""
        composed, poly, t = self._tail_weights()
        y = F.conv2d(c0, composed, None, padding=1)
        y.add_(F.pixel_shuffle(F.conv2d(intra, poly, None, padding=1), 2))
        # The bias map from its nine kinds of pixel: the interior value everywhere, then the border
        # rows and columns' differences, then the corners' (what the two differences missed).
        mid = t[:, :, 1:2, 1:2]
        y.add_(mid)
        for r, rows in ((0, slice(0, 1)), (2, slice(-1, None))):
            y[:, :, rows, :] += t[:, :, r:r + 1, 1:2] - mid
            y[:, :, :, rows] += t[:, :, 1:2, r:r + 1] - mid
            for q, cols in ((0, slice(0, 1)), (2, slice(-1, None))):
                y[:, :, rows, cols] += (t[:, :, r:r + 1, q:q + 1] - t[:, :, r:r + 1, 1:2]) - (t[:, :, 1:2, q:q + 1] - mid)
        return y


# ------------------------------------------------------------------------------------ view weights
class ConvBnReLU3d(nn.Module):
    """1x1x1 conv (no bias) + BN + ReLU (PixelwiseNet's blocks)."""

    def __init__(self, cin: int, cout: int):
        super().__init__()
        self.conv = nn.Conv3d(cin, cout, 1, bias=False)
        self.bn = nn.BatchNorm3d(cout, momentum=0.1)

    def forward(self, x: Tensor) -> Tensor:
        return F.relu(self.bn(self.conv(x)), inplace=True)


class PixelwiseNet(nn.Module):
    """Per-pixel visibility weight of one source view: similarity [B,1,D,H,W] -> [B,1,H,W] in (0,1)."""

    def __init__(self):
        super().__init__()
        self.conv0 = ConvBnReLU3d(1, 16)
        self.conv1 = ConvBnReLU3d(16, 8)
        self.conv2 = nn.Conv3d(8, 1, 1, bias=True)
        self.release_ops = False  # True: the release's conv3d / BN / ReLU volumes (GoMVS.configure)

    def forward(self, sim: Tensor) -> Tensor:
        if self.training or self.release_ops:  # BN batch statistics need the whole volume
            x = torch.sigmoid(self.conv2(self.conv1(self.conv0(sim))).squeeze(1))  # [B,D,H,W]
        else:
            x = self.per_voxel(sim)
            if x.dim() == 4 and x.shape[1] == 1 and sim.shape[2] != 1:  # the C path maximised already
                return x
        return x.max(dim=1, keepdim=True)[0]

    def per_voxel(self, sim: Tensor) -> Tensor:
        """Eval mode, float32 on CPU: the 1x1x1 convs as a per-voxel MLP in one C loop (the official's
        [B,16,D,H,W] volume and its BN/ReLU passes cost ~10x more); same layers, the BNs folded the
        way torch folds them. [B,D,H,W] before the max, or [B,1,H,W] already maximised (C path)."""
        lib = native.lib() if sim.device.type == "cpu" and sim.dtype in (torch.float32, torch.bfloat16) else None
        if lib is None:
            return torch.sigmoid(self.conv2(self.conv1(self.conv0(sim))).squeeze(1))
        b, _, d, h, w = sim.shape

        def affine(bn):
            a = bn.weight.float() / torch.sqrt(bn.running_var.float() + bn.eps)
            return a.contiguous(), (bn.bias.float() - bn.running_mean.float() * a).contiguous()

        a0, b0 = affine(self.conv0.bn)
        a1, b1 = affine(self.conv1.bn)
        w0, w1 = self.conv0.conv.weight.float().flatten().contiguous(), self.conv1.conv.weight.float().flatten(1).contiguous()
        w2 = self.conv2.weight.float().flatten().contiguous()
        sim = sim.float().contiguous()
        out = torch.empty(b, 1, h, w, dtype=torch.float32)
        for i in range(b):
            lib.pixelwise_weight(sim[i].data_ptr(), d, h * w, w0.numel(), w2.numel(), w0.data_ptr(), a0.data_ptr(),
                                 b0.data_ptr(), w1.data_ptr(), a1.data_ptr(), b1.data_ptr(), w2.data_ptr(),
                                 float(self.conv2.bias.float()), out[i].data_ptr(), torch.get_num_threads())
        return out.to(self.conv2.weight.dtype)


# ------------------------------------------------------------------------------------ GCA 3-D
class GoConv3D(nn.Module):
    """GCP + (3,1,1) aggregation conv over C*9 channels (+ BN + ReLU). [B,C,D,h,w] -> [B,C_out,D,h/s,w/s].

    ``out_mult`` = 4 gives GoUpConv3D's pre-shuffle conv (no BN here; the subclass adds it).
    """

    def __init__(self, cin: int, cout: int, stride: int = 1, bn: bool = True, relu: bool = True,
                 out_mult: int = 1):
        super().__init__()
        self.stride, self.relu = stride, relu
        self.conv3d = nn.Conv3d(cin * gcp.K2, cout * out_mult, (3, 1, 1), padding=(1, 0, 0), bias=False)
        self.bn = nn.BatchNorm3d(cout, momentum=0.1) if bn else None
        self.opts = GcpOptions()
        self.label = None  # its name in the per-layer profile (GCACostRegNet sets it)

    def aggregate(self, x: Tensor, hyp: Tensor, normal: Tensor, K: Tensor) -> Tensor:
        """GCP + aggregation conv: [B, C_out*out_mult, D, h', w'] (a pixel-major view for "banded")."""
        o = self.opts
        if o.impl == "banded":
            return gcp_fast.to_logical(gcp_fast.gcp_conv_fast(x, hyp, normal, K, self.conv3d.weight, self.stride,
                                                              o.inverse, o.max_elems))
        x = x.to(self.conv3d.weight.dtype)  # a layer may run in another precision than its input
        if o.impl == "reference":
            with profile.section("gathers", nbytes=3.0 * x.element_size() * x.shape[1] * gcp.K2 * x.shape[2]
                                 * (x.shape[3] // self.stride) * (x.shape[4] // self.stride), within="regularisation"):
                g = gcp.gcp_sample_reference(x, hyp, normal, K, self.stride, o.inverse)
            w = self.conv3d.weight
            with profile.section("convs", flops=2.0 * g.numel() * 3 * w.shape[0], within="regularisation"):
                return self.conv3d(g)
        return gcp.gcp_conv(x, hyp, normal, K, self.conv3d.weight, self.stride, o.inverse,
                            max_elems=o.max_elems, channels_last=True)

    def bn_affine(self, repeat: int = 1) -> tuple[Tensor | None, Tensor | None]:
        """Eval-mode BN as (scale, shift) per aggregation-conv output channel (float32), or (None, None)."""
        bn = self.bn
        if bn is None or self.training or bn.running_var is None:
            return None, None
        scale = bn.weight.float() / torch.sqrt(bn.running_var.float() + bn.eps)
        shift = bn.bias.float() - bn.running_mean.float() * scale
        return scale.repeat_interleave(repeat), shift.repeat_interleave(repeat)

    def fast_forward(self, x: Tensor, hyp: Tensor, normal: Tensor, K: Tensor, repeat: int = 1,
                     shuffle: bool = False, res: Tensor | None = None, consume_res: bool = False,
                     out: Tensor | None = None) -> Tensor | None:
        """The "banded" path in eval mode with BN + ReLU (+ pixel shuffle, + skip ``res``, logical
        [B,C,D,H,W]) fused into each band: physical [B,h',w',D,C_out*repeat] (shuffled: [B,2h',2w',D,C_out]);
        None where it does not apply (training, other impls). ``consume_res``: the C path may write
        the result over res's storage. ``out``: the C path writes into this physical buffer
        (arena.unet_slots); the other paths ignore it."""
        scale, shift = self.bn_affine(repeat)
        if self.opts.impl != "banded" or (self.bn is not None and scale is None):
            return None
        w, o = self.conv3d.weight, self.opts
        res_pm = None if res is None else gcp_fast.to_pixel_major(res)
        # ReLU commutes with the pixel shuffle, so the up-conv can fuse it too.
        if gcp_fast.native_applies(x, w):
            return gcp_fast.gcp_conv_native(x, hyp, normal, K, w, self.stride, o.inverse, o.max_elems, scale, shift,
                                            self.relu, shuffle, res_pm, consume_res, self.label, out)
        y = gcp_fast.gcp_conv_fast(x, hyp, normal, K, w, self.stride, o.inverse, o.max_elems, scale, shift, self.relu)
        if shuffle:
            y = gcp_fast.pixel_shuffle_pixel_major(y)
        return y if res_pm is None else y + res_pm.to(y.dtype)

    def post(self, y: Tensor) -> Tensor:
        if self.bn is not None:
            y = self.bn(y)
        return F.relu(y, inplace=True) if self.relu else y

    def forward(self, x: Tensor, hyp: Tensor, normal: Tensor, K: Tensor, out: Tensor | None = None) -> Tensor:
        """``out``: physical [B,h',w',D,C_out] buffer the C path writes into (else a new volume)."""
        y = self.fast_forward(x, hyp, normal, K, out=out)
        if y is not None:
            return gcp_fast.to_logical(y)
        return self.post(self.aggregate(x, hyp, normal, K))


def pixel_shuffle_3d(y: Tensor, r: int = 2) -> Tensor:
    """[B, C*r*r, D, h, w] -> [B, C, D, r*h, r*w]; channel order (c, r_y, r_x) as the official."""
    b, c4, d, h, w = y.shape
    c = c4 // (r * r)
    y = y.view(b, c, r, r, d, h, w).permute(0, 1, 4, 5, 2, 6, 3)
    return y.reshape(b, c, d, h * r, w * r)


class GoUpConv3D(GoConv3D):
    """GoConv3D at the low resolution with 4x the channels, then a 2x pixel shuffle in H, W, BN, ReLU."""

    def __init__(self, cin: int, cout: int):
        super().__init__(cin, cout, stride=1, out_mult=4)

    def forward(self, x: Tensor, hyp: Tensor, normal: Tensor, K: Tensor, res: Tensor | None = None,
                consume_res: bool = False) -> Tensor:
        """Up-conv of x, then ``+ res`` (the U-Net's skip connection, after the ReLU) if given.
        ``consume_res``: res is not used afterwards, so the sum may be written over it (eval, C path)."""
        # BN after the shuffle = BN of pre-shuffle channels (c, r_y, r_x) with channel c's statistics.
        y = self.fast_forward(x, hyp, normal, K, repeat=4, shuffle=True, res=res, consume_res=consume_res)
        if y is not None:  # shuffled in the pixel-major layout, so the output stays in it
            return gcp_fast.to_logical(y)
        if self.opts.impl == "banded":  # training: BN needs batch statistics after the shuffle
            y = gcp_fast.to_pixel_major(self.aggregate(x, hyp, normal, K))
            y = self.post(gcp_fast.to_logical(gcp_fast.pixel_shuffle_pixel_major(y)))
        else:
            y = pixel_shuffle_3d(self.aggregate(x, hyp, normal, K))
            if self.opts.channels_last:
                y = y.contiguous(memory_format=torch.channels_last_3d)
            y = self.post(y)
        return y if res is None else res + y


def geometry_pyramid(hyp: Tensor, normal: Tensor, K: Tensor, levels: int = 4) -> list[tuple[Tensor, Tensor, Tensor]]:
    """(hyp, normal, K) per U-Net level: nearest x0.5 (even pixels), K rows 0-1 halved (gomvs.md 1.6)."""
    out = [(hyp, normal, K)]
    for _ in range(levels - 1):
        hyp = F.interpolate(hyp, scale_factor=0.5, mode="nearest")
        normal = F.interpolate(normal, scale_factor=0.5, mode="nearest")
        K = torch.cat([K[:, 0:2] * 0.5, K[:, 2:3]], 1)
        out.append((hyp, normal, K))
    return out


class GCACostRegNet(nn.Module):
    """Geometrically consistent 3-D U-Net (base 8): cost [B,1,D,h,w] -> logits [B,1,D,h,w].

    hyp [B,D,h,w], normal [B,3,h,w] and K [B,3,3] at the stage resolution; h, w divisible by 8.
    """

    def __init__(self, cin: int = 1, base: int = 8):
        super().__init__()
        b = base
        self.conv0 = GoConv3D(cin, b)
        self.conv1 = GoConv3D(b, 2 * b, stride=2)
        self.conv2 = GoConv3D(2 * b, 2 * b)
        self.conv3 = GoConv3D(2 * b, 4 * b, stride=2)
        self.conv4 = GoConv3D(4 * b, 4 * b)
        self.conv5 = GoConv3D(4 * b, 8 * b, stride=2)
        self.conv6 = GoConv3D(8 * b, 8 * b)
        self.conv7 = GoUpConv3D(8 * b, 4 * b)
        self.conv9 = GoUpConv3D(4 * b, 2 * b)
        self.conv11 = GoUpConv3D(2 * b, b)
        self.prob = GoConv3D(b, 1, bn=False, relu=False)
        for name, m in self.named_children():
            m.label = name

    def out_shapes(self, x: Tensor) -> dict[str, tuple[int, ...]]:
        """Physical [B,h',w',D,C_out] shapes of the encoder's outputs for input x [B,C,D,h,w]: c0, t1
        (conv1), c2, t3 (conv3), c4, t5 (conv5), x6 (conv6)."""
        b, _, d, h, w = x.shape
        shapes = {}
        for key, layer in zip(("c0", "t1", "c2", "t3", "c4", "t5", "x6"),
                              (self.conv0, self.conv1, self.conv2, self.conv3, self.conv4, self.conv5, self.conv6)):
            h, w = gcp._out_size(h, layer.stride), gcp._out_size(w, layer.stride)
            shapes[key] = (b, h, w, d, layer.conv3d.weight.shape[0])
        return shapes

    def forward(self, x: Tensor, hyp: Tensor, normal: Tensor, K: Tensor, arena=None) -> Tensor:
        """``arena``: an arena.VolumeArena; in eval on CPU the encoder's volumes are then placed in it
        (arena.py: the pages of one forward's volumes are faulted in once, not per layer)."""
        g = geometry_pyramid(hyp, normal, K)
        use = arena is not None and x.device.type == "cpu" and not torch.is_grad_enabled() and not self.training
        o = unet_slots(arena, self.out_shapes(x)) if use else {}
        c0 = self.conv0(x, *g[0], out=o.get("c0"))
        c2 = self.conv2(self.conv1(c0, *g[0], out=o.get("t1")), *g[1], out=o.get("c2"))
        c4 = self.conv4(self.conv3(c2, *g[1], out=o.get("t3")), *g[2], out=o.get("c4"))
        x = self.conv6(self.conv5(c4, *g[2], out=o.get("t5")), *g[3], out=o.get("x6"))
        # The skips are dropped right after: the sums may overwrite them (one full-size volume less).
        x = self.conv7(x, *g[3], res=c4, consume_res=True)
        del c4
        x = self.conv9(x, *g[2], res=c2, consume_res=True)
        del c2
        if use:
            arena.discard(o["B"])  # t1 .. x6 and c4 are dead
        x = self.conv11(x, *g[1], res=c0, consume_res=True)
        del c0
        if use:
            arena.discard(o["C"])  # conv9's sum is read
        return self.prob(x, *g[0])
