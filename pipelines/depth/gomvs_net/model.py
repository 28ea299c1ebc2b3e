"""The GoMVS cascade (gomvs.md 1.0-1.8): FPN features, per-stage hypotheses, homography warping,
pixel-wise view weights, GCA U-Net, softmax and winner-take-all depth.

Parameter names equal the official release (``feature``, ``cost_regularization.{0,1,2}``,
``DepthNet.pixel_wise_net``). Beyond the release: any batch size, bounded memory (warping chunked
over depth, GCP in row bands), bf16/fp16 compute with geometry kept in float32, optional
inverse-depth hypotheses with a consistent GCP index, and a normals-from-depth fallback.
"""

from __future__ import annotations

import ctypes
from typing import Callable

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch import Tensor

from . import gcp, heap, native, profile
from .arena import VolumeArena
from .layers import FeatureNet, GCACostRegNet, GcpOptions, GoConv3D, PixelwiseNet

STAGE_SCALES = (4, 2, 1)  # stage s works at 1/scale of the input
GRID_CHUNK = 1 << 20  # elements of the next stage's full-resolution hypothesis grid built at once

# Under bf16 these U-Net layers keep their float32 weights and GEMMs. Where bf16 loses the near-tied
# depths (benchmarks/bench_gomvs_bf16.py; flipped pixels have a fp32 top-2 probability gap ~20x
# below the median): with every GEMM in bf16 but the logits layer (then with bf16-rounded weights),
# 96.8 % of pixels kept the fp32 depth on the 640x512 scene and 97.0 % on the golden vector's
# stage 3. Keeping the logits layer's own weights gives 97.6 % (golden); the last up-conv (conv11,
# whose sum with the skip is the logits' input) in float32 98.8 % (scene 99.1 %) for ~19 % of the
# U-Nets' GEMM FLOPs (+2-7 % bf16 CPU time); conv0's own weights 99.1 %, free (conv0 and prob are
# multiplied in float32 inside the gather anyway). Exact GEMM inputs in conv1-conv6 gained nothing:
# the layers after them smooth their rounding.
BF16_FLOAT32_LAYERS = ("conv0", "conv11", "prob")


# ------------------------------------------------------------------------------------ geometry
def homo_warp_similarity(src: Tensor, ref: Tensor, src_proj: Tensor, ref_proj: Tensor, hyp: Tensor,
                         max_elems: int | None = None, native_ok: bool = True) -> Tensor:
    """Channel-mean correlation of ref with the source warped at every hypothesis: [B,1,D,H,W].

    src, ref [B,C,H,W] (float32); *_proj [B,2,4,4] ([0] extrinsic, [1][:3,:3] K at this resolution);
    hyp [B,D,H,W]. Bilinear, zero padding, align_corners=True; points behind the source camera
    (z < 1e-6) sample zero. Chunked over D so the warped [B,C,D,H,W] volume stays under max_elems.

    Always float32, also under autocast: in bf16 the projection moves sampled pixels by up to ~1 px
    at 320 px (the warped similarity changed by 0.5 against a mean of 0.2 in training).
    native_ok False: grid_sample even where the C warping applies (the release's operations).
    """
    with torch.autocast(src.device.type, enabled=False):
        return _homo_warp_similarity(src.float(), ref.float(), src_proj.float(), ref_proj.float(), hyp.float(),
                                     max_elems, native_ok)


def _rotated_rays(src_proj: Tensor, ref_proj: Tensor, h: int, w: int) -> tuple[Tensor, Tensor]:
    """Reference pixel -> source frame: (rot_xyz [B,3,HW] = R [x, y, 1], trans [B,3,1]), float32."""
    def full(p: Tensor) -> Tensor:
        m = p[:, 0].clone()
        m[:, :3, :4] = p[:, 1, :3, :3] @ p[:, 0, :3, :4]
        return m

    proj = full(src_proj) @ torch.inverse(full(ref_proj))
    rot, trans = proj[:, :3, :3], proj[:, :3, 3:4]
    y, x = torch.meshgrid(torch.arange(h, dtype=torch.float32, device=src_proj.device),
                          torch.arange(w, dtype=torch.float32, device=src_proj.device), indexing="ij")
    xyz = torch.stack([x.reshape(-1), y.reshape(-1), torch.ones(h * w, device=src_proj.device)], 0)
    return rot @ xyz, trans


def _native_warp(feat: Tensor) -> bool:
    """Whether the C warping serves features [B,C,H,W]: CPU, no autograd, C within the kernel's limit."""
    return (feat.device.type == "cpu" and feat.shape[1] <= native.MAX_C and not torch.is_grad_enabled()
            and native.lib() is not None)


def warp_cost_native(srcs: list[Tensor], ref: Tensor, src_projs: list[Tensor], ref_proj: Tensor, hyp: Tensor,
                     weights: list[Tensor] | None) -> Tensor:
    """The C warping (native/gcp_kernels.c warp_cost) of all sources in one pass, float32 on CPU.

    srcs, ref [B,C,H,W] (float32, or all bfloat16: read as they are), src_projs [B,2,4,4] each, hyp [B,D,H,W]. weights None: the similarities
    [B,V-1,D,H,W] (the view-weight net needs them whole); else the view weights [B,1,H,W] per
    source, and the result is their weighted mean [B,1,D,H,W] with _matching_cost's operations in its
    order, so no per-source similarity volume is written or read back.
    """
    lib = native.lib()
    b, c, h, w = ref.shape
    d, n = hyp.shape[1], len(srcs)
    # bf16 features are read as they are (the kernel widens each value exactly, so the cost is the one
    # of their float32 copies): at 1152x864 the copies were 280 MB of fresh pages per forward.
    fdt = torch.bfloat16 if all(x.dtype == torch.bfloat16 for x in (ref, *srcs)) else torch.float32
    pm = [s.to(fdt).permute(0, 2, 3, 1).contiguous() for s in srcs]  # no copy for channels-last features
    ref_pm = ref.to(fdt).permute(0, 2, 3, 1).contiguous()
    rays = [_rotated_rays(p.float(), ref_proj.float(), h, w) for p in src_projs]
    rot_xyz = torch.stack([r for r, _ in rays], 1).contiguous()  # [B,n,3,HW]
    trans = torch.stack([t[:, :, 0] for _, t in rays], 1).contiguous()  # [B,n,3]
    hyp = hyp.float().contiguous()
    wgt = None if weights is None else torch.stack([x.float().reshape(b, h * w) for x in weights], 1).contiguous()
    out = torch.empty((b, n, d, h, w) if weights is None else (b, 1, d, h, w), dtype=torch.float32)
    for i in range(b):
        ptrs = (ctypes.c_void_p * n)(*[x[i].data_ptr() for x in pm])
        lib.warp_cost(ptrs, n, ref_pm[i].data_ptr(), int(fdt == torch.bfloat16), h, w, c, rot_xyz[i].data_ptr(),
                      trans[i].data_ptr(),
                      hyp[i].data_ptr(), d, None if wgt is None else wgt[i].data_ptr(), out[i].data_ptr(),
                      torch.get_num_threads())
    return out


def _homo_warp_similarity(src: Tensor, ref: Tensor, src_proj: Tensor, ref_proj: Tensor, hyp: Tensor,
                          max_elems: int | None, native_ok: bool = True) -> Tensor:
    b, c, h, w = src.shape
    d = hyp.shape[1]
    if native_ok and _native_warp(src):  # warping + correlation in C
        return warp_cost_native([src], ref, [src_proj], ref_proj, hyp, None)
    rot_xyz, trans = _rotated_rays(src_proj, ref_proj, h, w)
    chunk = d if max_elems is None else max(1, min(d, max_elems // max(b * c * h * w, 1)))
    sims = []
    for k0 in range(0, d, chunk):
        dh = hyp[:, k0:k0 + chunk].reshape(b, 1, -1, h * w)
        p = rot_xyz[:, :, None] * dh + trans[:, :, None]  # [B,3,Dc,HW]
        z = p[:, 2]
        gx = p[:, 0] / z / ((w - 1) / 2) - 1
        gy = p[:, 1] / z / ((h - 1) / 2) - 1
        behind = z < 1e-6
        gx = torch.where(behind, torch.full_like(gx, -99.0), gx)
        gy = torch.where(behind, torch.full_like(gy, -99.0), gy)
        grid = torch.stack([gx, gy], -1).view(b, -1, w, 2)  # [B, Dc*H, W, 2]
        warped = F.grid_sample(src, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
        warped = warped.view(b, c, -1, h, w)
        sims.append((warped * ref[:, :, None]).mean(1, keepdim=True))
        del warped, grid
    return torch.cat(sims, 2) if len(sims) > 1 else sims[0]


def first_stage_hypotheses(dmin: Tensor, dmax: Tensor, n: int, hw: tuple[int, int], inverse: bool) -> Tensor:
    """Stage 1: n samples from dmin to dmax inclusive, the same for every pixel: [B,n,h,w]."""
    k = torch.arange(n, dtype=torch.float32, device=dmin.device)[None]
    if inverse:
        lo, hi = 1.0 / dmax[:, None], 1.0 / dmin[:, None]
        v = 1.0 / (hi - k * (hi - lo) / (n - 1))
    else:
        v = dmin[:, None] + k * ((dmax - dmin)[:, None] / (n - 1))
    return v[:, :, None, None].expand(-1, -1, *hw).contiguous()


def next_stage_hypotheses(prev_depth: Tensor, n: int, ratio: float, interval: Tensor, full_hw: tuple[int, int],
                          scale: int, inverse: bool, inv_interval: Tensor | None = None,
                          max_elems: int | None = None) -> Tensor:
    """Stages 2, 3: n samples centred on the upsampled previous depth, half-range (n/2)*ratio*interval.

    As the official: the previous depth is bilinearly upsampled to full resolution, the [n, H, W]
    grid is built there (min + k * (max - min) / (n - 1), in float32 with the same operation order,
    since the GCP index divides by the tiny hypothesis step and amplifies any rounding) and
    trilinearly resized to the stage. The depth axis keeps its size, so the resize is done in chunks
    of hypotheses (bounded memory, same values). No clamping to the depth range (as the official).
    interval [B] float64. Returns [B,n,H/scale,W/scale] float32.
    """
    H, W = full_hw
    h, w = H // scale, W // scale
    cur = F.interpolate(prev_depth[:, None], size=full_hw, mode="bilinear", align_corners=False)[:, 0]
    b = cur.shape[0]
    if inverse:
        # Uniform in 1/d around 1/cur; the window slides (keeps its spacing) rather than cross 1/d = 0.
        half = (n / 2 * ratio * inv_interval).to(torch.float32).view(-1, 1, 1)
        inv_far = torch.maximum(1.0 / cur.clamp(min=1e-12) - half, 1e-3 * half)
        inv_near, inv_step = inv_far + 2 * half, 2 * half / (n - 1)
    else:
        half = (n / 2 * ratio * interval).to(torch.float32).view(-1, 1, 1)
        lo = cur - half
        step = ((cur + half) - lo) / (n - 1)
    out = torch.empty(b, n, h, w, dtype=torch.float32, device=cur.device)
    # Chunks of at most GRID_CHUNK elements (a 4 MB block, under heap.py's mmap threshold), so the heap
    # hands one chunk's pages to the next instead of faulting in a fresh full-resolution grid: the
    # [32, H, W] grid of stage 2, built in two passes, was ~14 % of a 640x512 forward's minor faults.
    # max_elems None (the release's formulation) keeps the whole grid.
    cap = None if max_elems is None else min(max_elems, GRID_CHUNK)
    chunk = n if cap is None else max(1, min(n, cap // max(b * H * W, 1)))
    for k0 in range(0, n, chunk):
        k = torch.arange(k0, min(n, k0 + chunk), dtype=torch.float32, device=cur.device).view(1, -1, 1, 1)
        # Inverse mode resizes the inverse depths, so the stage's lists stay exactly uniform in 1/d.
        if inverse:
            grid = inv_near[:, None] - k * inv_step[:, None]
        else:  # lo + k * step with the sum in place (the same rounding)
            grid = (k * step[:, None]).add_(lo[:, None])
        if scale != 1:
            grid = F.interpolate(grid[:, None], size=(grid.shape[1], h, w), mode="trilinear",
                                 align_corners=False)[:, 0]
        if inverse:
            torch.reciprocal(grid, out=out[:, k0:k0 + grid.shape[1]])
        else:
            out[:, k0:k0 + grid.shape[1]] = grid
    return out


def winner_take_all(prob: Tensor, hyp: Tensor) -> tuple[Tensor, Tensor]:
    """prob, hyp [B,D,H,W] -> depth (hypothesis of the argmax) and confidence (max prob), [B,H,W]."""
    conf, idx = prob.max(dim=1, keepdim=True)
    return torch.gather(hyp, 1, idx).squeeze(1), conf.squeeze(1)


def fronto_parallel_normals(b: int, h: int, w: int, device) -> Tensor:
    """(0, 0, -1) everywhere: rho = 1, GCP reduces to the plain 3x3 neighbourhood."""
    n = torch.zeros(b, 3, h, w, device=device)
    n[:, 2] = -1.0
    return n


# ------------------------------------------------------------------------------------ network
class DepthNet(nn.Module):
    """Holds the stage-1 pixel-wise view weight net (official name ``DepthNet.pixel_wise_net``)."""

    def __init__(self):
        super().__init__()
        self.pixel_wise_net = PixelwiseNet()


class GoMVS(nn.Module):
    """GoMVS cascade. See :meth:`forward` for inputs and outputs."""

    def __init__(self, ndepths=(48, 32, 8), depth_interval_ratios=(4.0, 1.0, 0.5), inverse_depth: bool = False):
        super().__init__()
        if len(ndepths) != 3 or len(depth_interval_ratios) != 3:
            raise ValueError("GoMVS has three stages: give 3 ndepths and 3 interval ratios")
        self.ndepths = tuple(int(n) for n in ndepths)
        self.ratios = tuple(float(r) for r in depth_interval_ratios)
        self.inverse_depth = inverse_depth
        self.feature = FeatureNet(8)
        self.cost_regularization = nn.ModuleList([GCACostRegNet(1, 8) for _ in range(3)])
        self.DepthNet = DepthNet()
        self.compute_dtype = torch.float32
        self.warp_max_elems: int | None = gcp.DEFAULT_MAX_ELEMS
        self.release_ops = False
        self.configure()

    def configure(self, impl: str = "banded", max_elems: int | None = gcp.DEFAULT_MAX_ELEMS,
                  channels_last: bool = False, dtype: torch.dtype | None = None,
                  gca_dtype: torch.dtype | None = None,
                  float32_layers: tuple[str, ...] | None = None) -> "GoMVS":
        """Choose the GCP implementation, the memory budget (elements; None = unbounded) and dtype.

        ``gca_dtype``: precision of the three GCA U-Nets' GEMMs (None = dtype); their volumes stay
        float32 on CPU. ``float32_layers``: the U-Net layers that keep their float32 weights and
        GEMMs under a bf16 ``gca_dtype`` (None = :data:`BF16_FLOAT32_LAYERS`; weights are taken as
        they are at this call, so configure bf16 from a float32 model). The FPN, view weights and
        matching run in dtype.
        """
        for m in self.modules():
            if isinstance(m, GoConv3D):
                m.opts = GcpOptions(impl, max_elems, channels_last, self.inverse_depth)
        # "reference" (the benchmark's official): also the FPN, view weights and warping as the release
        # computes them (torch layers one by one, grid_sample), not the fused forms the other impls use.
        self.release_ops = impl == "reference"
        self.feature.fused_tail = not self.release_ops
        for m in self.modules():
            if hasattr(m, "release_ops"):
                m.release_ops = self.release_ops
        self.warp_max_elems = max_elems
        if dtype is not None:
            self.compute_dtype = dtype
            if gca_dtype is None:
                gca_dtype = dtype
            keep = BF16_FLOAT32_LAYERS if float32_layers is None else tuple(float32_layers)
            keep = keep if gca_dtype == torch.bfloat16 else ()
            saved = {(s, n): {k: v.detach().float().clone() for k, v in getattr(reg, n).state_dict().items()}
                     for s, reg in enumerate(self.cost_regularization) for n in keep}
            self.to(dtype)
            self.cost_regularization.to(gca_dtype)
            for (s, n), state in saved.items():
                layer = getattr(self.cost_regularization[s], n).to(torch.float32)
                layer.load_state_dict(state)
        return self

    def _matching_cost(self, feats: list[Tensor], proj: Tensor, hyp: Tensor,
                       view_weights: list[Tensor] | None) -> tuple[Tensor, list[Tensor]]:
        """Weighted mean of the source views' similarities (gomvs.md 1.4, 1.5): cost [B,1,D,h,w] in the
        compute dtype, and the per-view weights [B,1,h,w] (computed here when ``view_weights`` is None,
        i.e. at stage 1, else the given ones)."""
        cost = wsum = None
        new_weights = []
        # On CPU the similarity, view weights and weighted mean stay float32 also under bf16: they are
        # cheap elementwise passes, and a bf16 cost volume (8-bit mantissa) rounded the U-Net's input
        # enough to flip near-tied depths (golden vector, stage 3: 96.6 % -> 97.0 % same depth as fp32).
        cdt = torch.float32 if feats[0].device.type == "cpu" else self.compute_dtype
        # The C warping takes the features as they are (bf16 too: no float32 copies, the same cost).
        c_path = cdt == torch.float32 and not self.release_ops and _native_warp(feats[0])
        if view_weights is not None and c_path:
            # All sources warped and weighted in one C pass: the same cost, no per-source volumes.
            with torch.autocast("cpu", enabled=False):
                cost = warp_cost_native(feats[1:], feats[0], [proj[:, i] for i in range(1, len(feats))], proj[:, 0],
                                        hyp, view_weights)
            return cost, view_weights
        ref = None if c_path else feats[0].float()
        for i in range(1, len(feats)):
            if c_path:
                with torch.autocast("cpu", enabled=False):
                    sim = warp_cost_native([feats[i]], feats[0], [proj[:, i]], proj[:, 0], hyp, None)
            else:
                sim = homo_warp_similarity(feats[i].float(), ref, proj[:, i], proj[:, 0], hyp,
                                           self.warp_max_elems, not self.release_ops).to(cdt)
            if view_weights is None:
                wgt = self.DepthNet.pixel_wise_net(sim).detach()  # [B,1,h,w]
                new_weights.append(wgt)
            else:
                wgt = view_weights[i - 1]
            cost = sim * wgt[:, :, None] if cost is None else cost + sim * wgt[:, :, None]
            wsum = wgt[:, :, None] if wsum is None else wsum + wgt[:, :, None]
            del sim
        return cost / (wsum + 1e-5), new_weights if view_weights is None else view_weights

    def forward(self, imgs: Tensor, proj_matrices: dict[str, Tensor], depth_values: Tensor,
                normal: Tensor | None = None,
                normal_fn: Callable[[Tensor, Tensor], Tensor] | None = None) -> dict:
        """Run the three stages.

        Args:
            imgs: [B,V,3,H,W] RGB/255, reference first; H, W multiples of 32.
            proj_matrices: {"stage1".."stage3": [B,V,2,4,4]}, [..,0] extrinsic, [..,1][:3,:3] K at the
                stage's resolution (H/4, H/2, H).
            depth_values: [B,L] the initial hypothesis list (official 192 values); only its first and
                last value and its length are used: interval = (last - first) / L.
            normal: [B,3,Hn,Wn] reference normals (camera frame, any resolution), or None: stage 1
                then uses fronto-parallel normals and later stages normals of the previous stage's
                depth via ``normal_fn(depth [B,h,w], K [B,3,3]) -> [B,3,h,w]``.
        Returns:
            {"stage1".."stage3": {"depth" [B,h,w], "photometric_confidence" [B,h,w],
             "prob_volume" [B,D,h,w], "depth_values" [B,D,h,w]}, plus the last stage's "depth" and
             "photometric_confidence"}; float32.
        """
        b, v, _, H, W = imgs.shape
        if H % 32 or W % 32:
            raise ValueError(f"image size {W}x{H} must be a multiple of 32 (pad it)")
        if imgs.device.type == "cpu":
            heap.bound_heap()  # freed volumes go back to the OS (see heap.py)
        dt = self.compute_dtype
        dv = depth_values.to(torch.float32)
        dmin, dmax = dv[:, 0], dv[:, -1]
        # Official: interval computed in double from the list's ends; divisor = the list length.
        interval = (dmax.double() - dmin.double()) / dv.shape[1]
        inv_interval = (1.0 / dmin.double() - 1.0 / dmax.double()) / dv.shape[1]
        with profile.conv_flops(self.feature, "feature"), heap.reuse_freed():
            feats = [self.feature(imgs[:, i].to(dt)) for i in range(v)]
        outputs: dict = {}
        depth = view_weights = None
        arena = VolumeArena()  # each U-Net's volumes in one buffer (arena.py)
        for s in range(3):
            key = f"stage{s + 1}"
            scale = STAGE_SCALES[s]
            h, w = H // scale, W // scale
            d_s = self.ndepths[s]
            # Bytes: the full-resolution grid (written, read) and the stage's hypothesis volume.
            with profile.section("upsampling", nbytes=4.0 * b * d_s * (2 * H * W + h * w) * (s > 0)):
                if s == 0:
                    hyp = first_stage_hypotheses(dmin, dmax, d_s, (h, w), self.inverse_depth)
                else:
                    hyp = next_stage_hypotheses(depth.detach().float(), d_s, self.ratios[s], interval,
                                                (H, W), scale, self.inverse_depth, inv_interval,
                                                self.warp_max_elems)
                proj = proj_matrices[key].to(torch.float32)
                K = proj[:, 0, 1, :3, :3]
                if normal is not None:
                    n_s = F.interpolate(normal.to(torch.float32), size=(h, w), mode="bilinear", align_corners=False)
                elif s == 0 or normal_fn is None:
                    n_s = fronto_parallel_normals(b, h, w, imgs.device)
                else:
                    n_s = normal_fn(F.interpolate(depth[:, None], size=(h, w), mode="nearest")[:, 0], K).float()
            c_s = feats[0][key].shape[1]
            # Bytes per sample and source view: 4 corners and the reference read, the warped value
            # written and read back, the similarity written (float32).
            with profile.section("warping", nbytes=4.0 * b * (v - 1) * d_s * h * w * (6 * c_s + 1)):
                cost, view_weights = self._matching_cost([f.pop(key) for f in feats], proj, hyp,
                                                         None if s == 0 else view_weights)
                # (pop: a stage's features are freed once its cost exists, before the U-Net's peak)
            if imgs.device.type == "cpu":  # the free heap pages of the last stage go back before the peak
                heap.trim()
            with profile.section("regularisation"):  # less the gathers and convs it contains (bench)
                logits = self.cost_regularization[s](cost, hyp, n_s, K, arena).squeeze(1).float()
                # Not kept for the next stage: held through its warping, the buffer raised the
                # forward's peak (640x512 bf16: 563 -> 686 MB at stage 3's warping).
                arena.release()
                del cost
                prob = F.log_softmax(logits, dim=1)
                # In place at inference (one full volume less to fault in); autograd needs exp's input.
                prob = torch.exp(prob) if prob.requires_grad else prob.exp_()
                depth, conf = winner_take_all(prob, hyp)
            outputs[key] = {"depth": depth, "photometric_confidence": conf, "prob_volume": prob,
                            "depth_values": hyp}
            if s < 2:
                with profile.section("upsampling"):
                    view_weights = [F.interpolate(wv, scale_factor=2.0, mode="nearest") for wv in view_weights]
        outputs["depth"] = outputs["stage3"]["depth"]
        outputs["photometric_confidence"] = outputs["stage3"]["photometric_confidence"]
        return outputs


def stage_projections(extrinsics: Tensor, intrinsics: Tensor) -> dict[str, Tensor]:
    """[B,V,4,4] extrinsics and [B,V,3,3] full-resolution K -> {"stageS": [B,V,2,4,4]} (K rows 0-1 / scale)."""
    out = {}
    for s, scale in enumerate(STAGE_SCALES):
        p = torch.zeros(*extrinsics.shape[:2], 2, 4, 4, dtype=torch.float32, device=extrinsics.device)
        p[:, :, 0] = extrinsics
        K = intrinsics.clone().float()
        K[:, :, :2] = K[:, :, :2] / scale
        p[:, :, 1, :3, :3] = K
        out[f"stage{s + 1}"] = p
    return out
