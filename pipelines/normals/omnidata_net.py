"""The Omnidata DPT-Hybrid normal network (``omnidata_dpt_normal_v2.ckpt``), in plain torch.

Architecture facts: reference/omnidata.md. Parameter names and shapes are those of the checkpoint
after its ``model.`` prefix is stripped (368 tensors, reference/omnidata_state_dict.tsv), so the
released file loads with ``strict=True``.

Why not timm: timm (>= 0.9) imports torchvision at import time, and torchvision's wheels pin one
exact torch build (CUDA on PyPI), so depending on it would replace the project's torch. The
backbone is small enough to write out: R50 (ResNetV2, no pre-activation, weight-standardised convs,
GroupNorm, TF-"SAME" padding on strided layers) -> 1x1 projection -> ViT-B/16 (12 blocks).
Its outputs match timm's ``vit_base_r50_s16_384`` to float precision on the same weights.

Shapes (B images, H and W multiples of 32):
    x [B,3,H,W] in [0,1] -> stage0 [B,256,H/4,W/4], stage1 [B,512,H/8,W/8],
    ViT blocks 8 and 11 [B,1+HW/256,768] -> reassemble -> fusion -> output [B,3,H,W] >= 0.
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch import Tensor

# ----------------------------------------------------------------------------- tensor functions


def pad_same(x: Tensor, k: int, s: int, value: float = 0.0) -> Tensor:
    """TensorFlow "SAME" padding: total max((ceil(n/s)-1)s + k - n, 0), the extra pixel bottom/right."""
    ih, iw = x.shape[-2:]
    ph = max((math.ceil(ih / s) - 1) * s + k - ih, 0)
    pw = max((math.ceil(iw / s) - 1) * s + k - iw, 0)
    if ph or pw:
        x = F.pad(x, (pw // 2, pw - pw // 2, ph // 2, ph - ph // 2), value=value)
    return x


def resize_pos_embed(pos: Tensor, gh: int, gw: int) -> Tensor:
    """[1,1+24*24,C] position table -> [1,1+gh*gw,C]: the grid part resized bilinearly
    (align_corners=False, as Omnidata's forward_flex does), the cls entry kept."""
    tok, grid = pos[:, :1], pos[0, 1:]
    g0 = int(math.isqrt(grid.shape[0]))
    grid = grid.reshape(1, g0, g0, -1).permute(0, 3, 1, 2)
    grid = F.interpolate(grid, size=(gh, gw), mode="bilinear", align_corners=False)
    grid = grid.permute(0, 2, 3, 1).reshape(1, gh * gw, -1)
    return torch.cat([tok, grid], 1)


# ----------------------------------------------------------------------------- ResNetV2 (R50 stem + 3 stages)


class StdConv2dSame(nn.Conv2d):
    """Conv with weight standardisation ((w - mean) / sqrt(var + eps) per output channel) and
    TF-SAME padding when strided (symmetric k//2 otherwise: identical for stride 1, odd k)."""

    def __init__(self, cin: int, cout: int, k: int, stride: int = 1, eps: float = 1e-8):
        super().__init__(cin, cout, k, stride=stride, padding=0 if stride > 1 else k // 2, bias=False)
        self.eps = eps

    def forward(self, x: Tensor) -> Tensor:
        if self.stride[0] > 1:
            x = pad_same(x, self.kernel_size[0], self.stride[0])
        w = self.weight
        flat = w.reshape(w.shape[0], -1)
        mean = flat.mean(1, keepdim=True)
        var = flat.var(1, unbiased=False, keepdim=True)
        w = ((flat - mean) / torch.sqrt(var + self.eps)).reshape_as(w)
        return F.conv2d(x, w, None, self.stride, self.padding)


def group_norm(c: int) -> nn.GroupNorm:
    return nn.GroupNorm(32, c, eps=1e-5)


class Stem(nn.Module):
    """7x7/2 conv -> GN + ReLU -> 3x3/2 max pool (SAME padding with -inf)."""

    def __init__(self):
        super().__init__()
        self.conv = StdConv2dSame(3, 64, 7, stride=2)
        self.norm = group_norm(64)

    def forward(self, x: Tensor) -> Tensor:
        x = F.relu(self.norm(self.conv(x)))
        return F.max_pool2d(pad_same(x, 3, 2, value=float("-inf")), 3, 2)


class Downsample(nn.Module):
    def __init__(self, cin: int, cout: int, stride: int):
        super().__init__()
        self.conv = StdConv2dSame(cin, cout, 1, stride=stride)
        self.norm = group_norm(cout)

    def forward(self, x: Tensor) -> Tensor:
        return self.norm(self.conv(x))


class Bottleneck(nn.Module):
    """1x1 -> 3x3 (stride) -> 1x1 with GN; ReLU after the residual sum (no pre-activation)."""

    def __init__(self, cin: int, cout: int, stride: int, first: bool):
        super().__init__()
        mid = cout // 4
        if first:
            self.downsample = Downsample(cin, cout, stride)
        self.conv1, self.norm1 = StdConv2dSame(cin, mid, 1), group_norm(mid)
        self.conv2, self.norm2 = StdConv2dSame(mid, mid, 3, stride=stride), group_norm(mid)
        self.conv3, self.norm3 = StdConv2dSame(mid, cout, 1), group_norm(cout)

    def forward(self, x: Tensor) -> Tensor:
        short = self.downsample(x) if hasattr(self, "downsample") else x
        y = F.relu(self.norm1(self.conv1(x)))
        y = F.relu(self.norm2(self.conv2(y)))
        y = self.norm3(self.conv3(y))
        return F.relu(y + short)


class Stage(nn.Module):
    def __init__(self, cin: int, cout: int, depth: int, stride: int):
        super().__init__()
        self.blocks = nn.Sequential(*[Bottleneck(cin if i == 0 else cout, cout, stride if i == 0 else 1, i == 0)
                                      for i in range(depth)])

    def forward(self, x: Tensor) -> Tensor:
        return self.blocks(x)


class ResNetV2Backbone(nn.Module):
    """R50 trunk of the hybrid ViT: layers (3, 4, 9); returns all three stage outputs."""

    def __init__(self):
        super().__init__()
        self.stem = Stem()
        self.stages = nn.ModuleList([Stage(64, 256, 3, 1), Stage(256, 512, 4, 2), Stage(512, 1024, 9, 2)])

    def forward(self, x: Tensor) -> list[Tensor]:
        x = self.stem(x)
        outs = []
        for stage in self.stages:
            x = stage(x)
            outs.append(x)
        return outs


class HybridEmbed(nn.Module):
    def __init__(self):
        super().__init__()
        self.backbone = ResNetV2Backbone()
        self.proj = nn.Conv2d(1024, 768, 1)


# ----------------------------------------------------------------------------- ViT-B


class Attention(nn.Module):
    def __init__(self, dim: int = 768, heads: int = 12):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(dim, dim * 3)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: Tensor) -> Tensor:
        b, n, c = x.shape
        q, k, v = self.qkv(x).reshape(b, n, 3, self.heads, c // self.heads).permute(2, 0, 3, 1, 4)
        x = F.scaled_dot_product_attention(q, k, v)  # scale 1/sqrt(64), as timm
        return self.proj(x.transpose(1, 2).reshape(b, n, c))


class Mlp(nn.Module):
    def __init__(self, dim: int = 768, hidden: int = 3072):
        super().__init__()
        self.fc1, self.fc2 = nn.Linear(dim, hidden), nn.Linear(hidden, dim)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(F.gelu(self.fc1(x)))


class Block(nn.Module):
    def __init__(self, dim: int = 768):
        super().__init__()
        self.norm1, self.attn = nn.LayerNorm(dim, eps=1e-6), Attention(dim)
        self.norm2, self.mlp = nn.LayerNorm(dim, eps=1e-6), Mlp(dim)

    def forward(self, x: Tensor) -> Tensor:
        x = x + self.attn(self.norm1(x))
        return x + self.mlp(self.norm2(x))


class HybridViT(nn.Module):
    """``vit_base_r50_s16_384`` with the parameters timm gives it (head and final norm included,
    though DPT never uses their outputs, so the checkpoint loads strictly)."""

    def __init__(self):
        super().__init__()
        self.cls_token = nn.Parameter(torch.zeros(1, 1, 768))
        self.pos_embed = nn.Parameter(torch.zeros(1, 577, 768))
        self.patch_embed = HybridEmbed()
        self.blocks = nn.ModuleList([Block() for _ in range(12)])
        self.norm = nn.LayerNorm(768, eps=1e-6)
        self.head = nn.Linear(768, 1000)

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """x [B,3,H,W] -> (stage0 [B,256,H/4,W/4], stage1 [B,512,H/8,W/8], block 8, block 11 tokens)."""
        b, _, h, w = x.shape
        s0, s1, s2 = self.patch_embed.backbone(x)
        t = self.patch_embed.proj(s2).flatten(2).transpose(1, 2)
        t = torch.cat([self.cls_token.expand(b, -1, -1), t], 1) + resize_pos_embed(self.pos_embed, h // 16, w // 16)
        taps = []
        for i, blk in enumerate(self.blocks):
            t = blk(t)
            if i in (8, 11):  # DPT's hooks for the hybrid (returned explicitly, no global hook dict)
                taps.append(t)
        return s0, s1, taps[0], taps[1]


# ----------------------------------------------------------------------------- DPT reassemble + fusion


class ProjectReadout(nn.Module):
    """Concatenate each patch token with the cls token, Linear(1536 -> 768) + GELU."""

    def __init__(self, dim: int = 768):
        super().__init__()
        self.project = nn.Sequential(nn.Linear(2 * dim, dim), nn.GELU())

    def forward(self, t: Tensor) -> Tensor:
        patches = t[:, 1:]
        return self.project(torch.cat([patches, t[:, :1].expand_as(patches)], -1))


class Pretrained(nn.Module):
    """DPT's ``pretrained``: the backbone plus the reassembly of ViT tokens into feature maps.

    ``act_postprocess{3,4}`` keep the Sequential indices of the original (1, 2 are the parameter-free
    transpose/unflatten, done inline here), so their keys match the checkpoint.
    """

    def __init__(self):
        super().__init__()
        self.model = HybridViT()
        self.act_postprocess3 = nn.Sequential(ProjectReadout(), nn.Identity(), nn.Identity(), nn.Conv2d(768, 768, 1))
        self.act_postprocess4 = nn.Sequential(ProjectReadout(), nn.Identity(), nn.Identity(), nn.Conv2d(768, 768, 1),
                                              nn.Conv2d(768, 768, 3, stride=2, padding=1))

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        h, w = x.shape[-2:]
        l1, l2, t3, t4 = self.model(x)

        def grid(t: Tensor, post: nn.Sequential) -> Tensor:
            f = post[0](t).transpose(1, 2).reshape(t.shape[0], 768, h // 16, w // 16)
            for layer in post[3:]:
                f = layer(f)
            return f

        return l1, l2, grid(t3, self.act_postprocess3), grid(t4, self.act_postprocess4)


class ResidualConvUnit(nn.Module):
    def __init__(self, c: int = 256):
        super().__init__()
        self.conv1, self.conv2 = nn.Conv2d(c, c, 3, padding=1), nn.Conv2d(c, c, 3, padding=1)

    def forward(self, x: Tensor) -> Tensor:
        # Not in-place: x is the residual.
        return self.conv2(F.relu(self.conv1(F.relu(x)))) + x


class FusionBlock(nn.Module):
    def __init__(self, c: int = 256):
        super().__init__()
        self.resConfUnit1, self.resConfUnit2 = ResidualConvUnit(c), ResidualConvUnit(c)
        self.out_conv = nn.Conv2d(c, c, 1)

    def forward(self, x: Tensor, skip: Tensor | None = None) -> Tensor:
        # refinenet4 has no skip, so its resConfUnit1 is never used (its weights still load).
        if skip is not None:
            x = x + self.resConfUnit1(skip)
        x = self.resConfUnit2(x)
        x = F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=True)
        return self.out_conv(x)


class Upsample2(nn.Module):
    def forward(self, x: Tensor) -> Tensor:
        return F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=True)


class Scratch(nn.Module):
    def __init__(self, c: int = 256, out_channels: int = 3):
        super().__init__()
        self.layer1_rn = nn.Conv2d(256, c, 3, padding=1, bias=False)
        self.layer2_rn = nn.Conv2d(512, c, 3, padding=1, bias=False)
        self.layer3_rn = nn.Conv2d(768, c, 3, padding=1, bias=False)
        self.layer4_rn = nn.Conv2d(768, c, 3, padding=1, bias=False)
        self.refinenet1, self.refinenet2 = FusionBlock(c), FusionBlock(c)
        self.refinenet3, self.refinenet4 = FusionBlock(c), FusionBlock(c)
        # Indices 0/2/4 carry weights, as in the checkpoint; the last ReLU is non_negative=True.
        self.output_conv = nn.Sequential(
            nn.Conv2d(c, c // 2, 3, padding=1), Upsample2(), nn.Conv2d(c // 2, 32, 3, padding=1), nn.ReLU(),
            nn.Conv2d(32, out_channels, 1), nn.ReLU(), nn.Identity())

    def forward(self, l1: Tensor, l2: Tensor, l3: Tensor, l4: Tensor) -> Tensor:
        p4 = self.refinenet4(self.layer4_rn(l4))
        p3 = self.refinenet3(p4, self.layer3_rn(l3))
        p2 = self.refinenet2(p3, self.layer2_rn(l2))
        p1 = self.refinenet1(p2, self.layer1_rn(l1))
        return self.output_conv(p1)


class OmnidataDPTHybrid(nn.Module):
    """DPT-Hybrid (vitb_rn50_384, features 256, readout 'project', no BN, non-negative output).

    forward: x [B,3,H,W] RGB in [0,1] (H, W multiples of 32; 384 as trained) -> [B,3,H,W] >= 0,
    the normal coded as (n + 1) / 2 in the OpenCV camera frame (clamp to [0,1], then n = 2c - 1).
    """

    def __init__(self, out_channels: int = 3):
        super().__init__()
        self.pretrained = Pretrained()
        self.scratch = Scratch(256, out_channels)

    def forward(self, x: Tensor) -> Tensor:
        h, w = x.shape[-2:]
        if h % 32 or w % 32:
            raise ValueError(f"Omnidata DPT needs H and W multiples of 32, got {h}x{w}")
        return self.scratch(*self.pretrained(x))
