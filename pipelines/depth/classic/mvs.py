"""Training-free cascade plane sweep with geometrically consistent propagation (the no-weights default).

Per reference view, coarse to fine (GoMVS cascade, reference/gomvs.md 1.2):
  stage 1 (1/4 res): hypotheses uniform in inverse depth over the whole range, shared by all pixels;
  stages 2, 3 (1/2, full res): a narrow per-pixel range centred on the upsampled previous depth.
At each stage: warp the sources onto every hypothesis (cost.warp_sources), windowed ZNCC per source,
mean of the best-k sources (occlusion robustness), GCP aggregation along the planes given by normals
(propagate.aggregate; normals from the coarser stage's depth by the closed form, or the given normal
map), winner-take-all, parabola sub-hypothesis refinement.

Confidence in [0, 1]: per stage, the aggregated ZNCC at the winner mapped through a ramp, times the
stage-1 uniqueness (softmax mass around the winner over the full range). Textureless pixels have
ZNCC ~ 0 (variance floor) and a flat stage-1 curve, so they land far below `fusion_threshold`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import torch
import torch.nn.functional as F

from pipelines.errors import GomvsError

from . import cost as C
from . import geometric, planar
from .propagate import aggregate, normals


@dataclass
class ClassicConf:
    """Options of the training-free method (all recorded in the depth manifest)."""

    factors: tuple[int, ...] = (4, 2, 1)
    """Downsampling factor of each cascade stage (powers of two, coarse to fine)."""
    ndepths: tuple[int, ...] = (48, 10, 5)
    """Hypotheses per stage. Stage 1 spans the whole range uniformly in 1/depth."""
    range_steps: tuple[float, ...] = (2.0, 1.5)
    """Half-range of stage s >= 2, in units of stage s-1's hypothesis step at that pixel."""
    windows: tuple[int, ...] = (5, 5, 5)
    """ZNCC window side (pixels at the stage's resolution)."""
    dilations: tuple[tuple[int, ...], ...] = ((1, 2, 4), (1, 2, 4), (1,))
    """GCP aggregation passes per stage: one 3x3 pass per dilation (support grows to ~2*sum+1)."""
    gcp: bool = True
    """Propagate neighbours' costs along their local planes; False = fronto-parallel (ablation)."""
    topk: int = 2
    """Average the k best source views per pixel and hypothesis (occlusion robustness)."""
    var_floor: float = 1e-4
    """Variance floor of ZNCC (intensities in [0,1]); patches flatter than ~sqrt of it score ~0."""
    edge_gamma: float = 0.08
    """Edge-aware aggregation weight exp(-|dI| / gamma) (intensity units)."""
    tau: float = 0.05
    """Softmax temperature of the stage-1 uniqueness (ZNCC units)."""
    ncc_lo: float = 0.2
    """Aggregated ZNCC at or below this gives confidence 0; ramps linearly to 1 at ncc_hi."""
    ncc_hi: float = 0.7
    """Aggregated ZNCC at or above this gives full photometric confidence."""
    passes: int = 2
    """1 = photometric sweep only (the previous method, `--method classic-sweep`); 2 = then refine every
    view against its sources' pass-1 depths and make confidence geometric consistency (geometric.py)."""
    geo_px: float = 1.0
    """Pass 2: a source agrees when the forward-backward reprojection error is under this (pixels) ..."""
    geo_rel: float = 0.01
    """... and the depths differ by less than this fraction."""
    geo_weight: float = 0.2
    """Pass 2 candidate score: ZNCC + geo_weight per agreeing source (up to geo_views)."""
    geo_views: int = 2
    """Agreeing sources for full confidence (confidence = min(agreeing, geo_views) / geo_views)."""
    geo_pixel_vote: float = 0.5
    """Pass 2 confidence: a source whose round trip lands within geo_px pixels but not within geo_rel
    of depth counts this much of a vote (a strict one counts 1; geometric.vote_confidence). On a
    narrow video baseline 1 % of depth is under a pixel of parallax: two sources within a pixel then
    make a depth confident where one would need sub-pixel agreement. 0 = strict votes only."""
    geo_step: float = 0.0
    """Pass 2 local sweep: +-this fraction of the depth around the winning candidate (0 = none: on
    the development scene it changed no figure and costs a third of pass 2)."""
    planar: bool = True
    """Pass 2: complete the pixels no source agrees with from planes through the confident ones
    (planar.py, ACMP-style), where the plane is photometrically no worse than the current depth."""
    planar_cells: int = 40
    """Anchor cells along the image's shorter side (one confident anchor per cell)."""
    planar_edge: float = 0.25
    """Longest triangle side, as a share of the image's larger side (planar.plane_depth max_edge).
    0.6 gave the same figures on 6 development scenes but bridged a synthetic 2 m -> 6 m step
    (tests/depth/test_classic_planar.py) that 0.25 leaves open."""
    planar_window: int = 9
    """ZNCC window comparing the plane's depth with the current one (wider than the sweep's:
    weak texture needs more pixels to say anything)."""
    planar_margin: float = 0.05
    """The plane wins where its ZNCC is at least the current depth's minus this."""
    planar_conf: float = 0.0
    """Confidence of a plane depth no source agrees with. 0: confidence keeps meaning "a source
    agrees" (a plane a source confirms gets the geometric confidence). On 6 development scenes
    0.5 raised the confident coverage 0.74 -> 0.84 but changed no fused F-score (fusion's
    multi-view check drops them), so the honest 0 is the default."""
    fusion_threshold: float | None = None
    """Confidence threshold fusion defaults to (None: 0.3 for the photometric confidence of passes=1,
    0.4 for the geometric one of passes=2, i.e. at least one agreeing source of two)."""
    threads: int = 1
    """torch intra-op threads while `predict` runs (0 = leave torch's setting). The method is many
    small memory-bound ops: on the shared 2-core box 1 thread ran a view in ~3 s where 2 threads
    took ~20 s (thread spinning under contention; remeasured at load 29, 640x480, 4 sources: pass 1
    3.6 CPU-s / 13 s wall with 1 thread, 21.8 CPU-s / 131 s wall with 2). Both cores: `--workers 2`
    (one thread each). Restored afterwards."""

    @property
    def fusion_thresh(self) -> float:
        if self.fusion_threshold is not None:
            return self.fusion_threshold
        return 0.3 if self.passes == 1 else 0.4

    def __post_init__(self):
        n = len(self.factors)
        if not (len(self.ndepths) == len(self.windows) == len(self.dilations) == n
                and len(self.range_steps) == n - 1):
            raise GomvsError("classic depth: factors, ndepths, windows, dilations need one entry per "
                             "stage and range_steps one fewer; fix the method options")
        if any(f < 1 or f & (f - 1) for f in self.factors) or list(self.factors) != sorted(self.factors, reverse=True):
            raise GomvsError("classic depth: stage factors must be decreasing powers of two, e.g. 4,2,1")
        if any(d < 3 for d in self.ndepths):
            raise GomvsError("classic depth: every stage needs at least 3 hypotheses")
        if self.passes not in (1, 2) or self.geo_views < 1:
            raise GomvsError("classic depth: passes must be 1 or 2 and geo_views at least 1")

    @classmethod
    def from_options(cls, options: dict | None) -> "ClassicConf":
        """Build from free-form method options (unknown keys are an error, lists become tuples)."""
        options = dict(options or {})
        names = {f.name for f in fields(cls)}
        bad = sorted(set(options) - names)
        if bad:
            raise GomvsError(f"classic depth: unknown method option(s) {', '.join(bad)}; "
                             f"known: {', '.join(sorted(names))}")
        for k, v in options.items():
            if isinstance(v, list):
                options[k] = tuple(tuple(x) if isinstance(x, list) else x for x in v)
        return cls(**options)


# ----------------------------------------------------------------------------- helpers
def upsample(t: torch.Tensor, size: tuple[int, int], factor: int, mode: str = "bilinear") -> torch.Tensor:
    """[C,h,w] -> [C,H,W] where high-res pixel x samples low-res x / factor (integer-pixel convention)."""
    H, W = size
    h, w = t.shape[-2:]
    ys = torch.arange(H, dtype=t.dtype, device=t.device) / factor
    xs = torch.arange(W, dtype=t.dtype, device=t.device) / factor
    gy, gx = torch.meshgrid(ys / max((h - 1) / 2, 1e-9) - 1, xs / max((w - 1) / 2, 1e-9) - 1, indexing="ij")
    grid = torch.stack([gx, gy], -1).unsqueeze(0)
    return F.grid_sample(t.unsqueeze(0), grid, mode=mode, padding_mode="border", align_corners=True)[0]


def scale_K(K: torch.Tensor, f: int) -> torch.Tensor:
    K = K.clone()
    K[..., :2, :] /= f
    return K


def wta_refine(agg: torch.Tensor, hyp: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Winner-take-all + parabola through the winner and its two neighbours.

    agg, hyp [D,h,w] -> (offset [h,w] in steps, in [-0.5, 0.5]; peak similarity [h,w]; winner
    index [h,w]). The vertex offset is clamped to half a step so a flat or one-sided curve cannot
    throw the depth out of its bin; `_depth_from` applies it (in 1/depth for stage 1's inverse list).
    """
    D = agg.shape[0]
    peak, k = agg.max(0)
    km, kp = (k - 1).clamp(min=0), (k + 1).clamp(max=D - 1)
    sm, sp = agg.gather(0, km[None])[0], agg.gather(0, kp[None])[0]
    denom = sm - 2 * peak + sp
    off = torch.where(denom < -1e-6, 0.5 * (sm - sp) / denom.clamp(max=-1e-6), torch.zeros_like(peak))
    off = torch.where((k == 0) | (k == D - 1), torch.zeros_like(off), off).clamp(-0.5, 0.5)
    return off, peak, k


def _inverse_linspace(dmin: float, dmax: float, n: int, like: torch.Tensor) -> torch.Tensor:
    """n depths uniform in 1/d from dmin to dmax: [n]."""
    inv = torch.linspace(1.0 / dmin, 1.0 / dmax, n, dtype=like.dtype, device=like.device)
    return 1.0 / inv


# ----------------------------------------------------------------------------- the method
@torch.inference_mode()
def estimate(imgs: torch.Tensor, extrinsics: torch.Tensor, intrinsics: torch.Tensor,
             depth_range: tuple[float, float], conf: ClassicConf,
             normal: torch.Tensor | None = None) -> dict:
    """Depth of view 0 from views 1.. .

    imgs [V,3,H,W] in [0,1] (reference first), extrinsics [V,4,4] world->camera, intrinsics
    [V,3,3] at H,W, depth_range (dmin, dmax), normal [3,H,W] camera frame or None.
    Returns depth [H,W], confidence [H,W] in [0,1], confidence_stages list of [H,W], and
    per-stage diagnostics under "stages".
    """
    V, _, H, W = imgs.shape
    if V < 2:
        raise GomvsError("classic depth: needs a reference and at least one source view")
    dmin, dmax = float(depth_range[0]), float(depth_range[1])
    if not (0 < dmin < dmax and math.isfinite(dmax)):
        raise GomvsError(f"classic depth: bad depth range ({dmin}, {dmax}); check the cam files")
    imgs = imgs.float()
    E, K = extrinsics.float(), intrinsics.float()
    gray_full = C.to_gray(imgs)
    depth = step = None
    u1 = None
    conf_stages, stages = [], []
    prev_f = None
    for s, f in enumerate(conf.factors):
        D = conf.ndepths[s]
        gray = C.downsample(gray_full, f)
        Ks = scale_K(K, f)
        h, w = gray.shape[-2:]
        if s == 0:
            hyp = _inverse_linspace(dmin, dmax, D, gray).view(D, 1, 1).expand(D, h, w)
            inverse = True
        else:
            r = prev_f // f
            centre = upsample(depth[None], (h, w), r)[0]
            half = conf.range_steps[s - 1] * upsample(step[None], (h, w), r)[0]
            centre = torch.maximum(centre, half + 1e-3 * dmin)  # keep every hypothesis positive
            lin = torch.linspace(-1, 1, D, dtype=gray.dtype, device=gray.device).view(D, 1, 1)
            hyp = centre + lin * half
            inverse = False
        warped, valid = C.warp_sources(gray[1:], Ks[0], E[0], Ks[1:], E[1:], hyp)
        sim = C.zncc_volume(gray[:1], warped, valid, conf.windows[s], conf.var_floor)
        del warped, valid
        cost = C.best_k_mean(sim, conf.topk)
        del sim
        shared = s == 0
        if not conf.gcp:
            nrm = None
        elif normal is not None:
            nrm = F.normalize(C.downsample(normal.float()[None], f)[0], dim=0)
        elif s == 0:
            # No coarser stage to take normals from: a fronto-parallel pass gives a first depth,
            # its closed-form normals then steer the GCP pass on the same raw costs.
            agg0 = aggregate(cost, hyp, None, Ks[0], gray[0], conf.dilations[s], conf.edge_gamma,
                             inverse, shared)
            off0, _, k0 = wta_refine(agg0, hyp)
            nrm = normals(_depth_from(hyp, k0, off0, inverse), Ks[0])
            del agg0
        else:
            # Normals of the coarser stage's depth, fitted at its resolution (4x cheaper than on
            # the upsampled map, and the same plane) and carried up.
            nrm = F.normalize(upsample(normals(depth, scale_K(K[0], prev_f)), (h, w), r, "nearest"), dim=0)
        agg = aggregate(cost, hyp, nrm, Ks[0], gray[0], conf.dilations[s], conf.edge_gamma, inverse, shared)
        off, peak, k = wta_refine(agg, hyp)
        depth = _depth_from(hyp, k, off, inverse)
        step = _local_step(hyp, k, inverse, depth)
        photo = ((peak - conf.ncc_lo) / (conf.ncc_hi - conf.ncc_lo)).clamp(0, 1)
        if s > 0:
            # A winner on the edge of a narrow range means the surface may lie outside it
            # (the coarser stage was off): halve the confidence there.
            photo = torch.where((k == 0) | (k == D - 1), 0.5 * photo, photo)
        if s == 0:
            # Uniqueness over the full range: a repeated or flat matching curve spreads the mass.
            p = torch.softmax(agg / conf.tau, 0)
            u1 = sum(p.gather(0, (k + o).clamp(0, D - 1)[None])[0] for o in (-1, 0, 1)
                     ) - torch.where((k == 0) | (k == D - 1), p.gather(0, k[None])[0], torch.zeros_like(peak))
            u1 = u1.clamp(0, 1)
            c = photo * u1
        else:
            c = photo
        conf_stages.append(c)
        stages.append({"factor": f, "depth": depth, "peak": peak, "index": k})
        prev_f = f
    size = (H, W)
    up = [upsample(c[None], size, conf.factors[i])[0] for i, c in enumerate(conf_stages)]
    depth_full = upsample(depth[None], size, conf.factors[-1])[0]
    confidence = up[-1] * up[0] if len(up) > 1 else up[0]
    return {"depth": depth_full, "confidence": confidence.clamp(0, 1), "confidence_stages": up,
            "stages": stages}


def _depth_from(hyp, k, off, inverse):
    """Depth of the refined winner: hypothesis k plus a fractional step (in 1/d when inverse)."""
    D = hyp.shape[0]
    h0 = hyp.gather(0, k[None])[0]
    k2 = (k + torch.sign(off).long()).clamp(0, D - 1)
    h1 = hyp.gather(0, k2[None])[0]
    a = off.abs()
    if inverse:
        return 1.0 / ((1 - a) / h0 + a / h1)
    return (1 - a) * h0 + a * h1


def _local_step(hyp, k, inverse, depth):
    """Hypothesis spacing in depth at each pixel's estimate: [h,w]."""
    if inverse:
        dinv = (1.0 / hyp[0, 0, 0] - 1.0 / hyp[1, 0, 0]).abs()
        return depth * depth * dinv
    return (hyp[1] - hyp[0]).abs()


# ----------------------------------------------------------------------------- backend interface
class _threads:
    """Set torch's intra-op threads for a block and restore them (conf.threads 0 = leave as is)."""

    def __init__(self, n: int):
        self.n = n

    def __enter__(self):
        self.before = torch.get_num_threads()
        if self.n > 0:
            torch.set_num_threads(self.n)

    def __exit__(self, *exc):
        torch.set_num_threads(self.before)


def _mask_padding(out: dict, sample: dict) -> dict:
    vhw = sample.get("valid_hw")
    if vhw is not None:  # padding holds no real pixels: no estimate there
        mask = torch.zeros_like(out["confidence"], dtype=torch.bool)
        mask[: vhw[0], : vhw[1]] = True
        out["confidence"] = out["confidence"] * mask
        out["confidence_stages"] = [c * mask for c in out.get("confidence_stages", [])]
    return out


@torch.inference_mode()
def complete_planar(sample: dict, out: dict, src_depths: list, conf: ClassicConf) -> dict:
    """Replace pass 2's unconfirmed depths by the plane of the confirmed ones around them (planar.py)
    where the plane is photometrically no worse, or a source agrees with it. out: geometric.refine's
    dict (depth, confidence [H,W]); returns it with both updated and "planar" [H,W] bool added."""
    depth, confidence = out["depth"], out["confidence"]
    imgs = torch.as_tensor(sample["imgs"]).float()
    K, E = torch.as_tensor(sample["intrinsics"]).float(), torch.as_tensor(sample["extrinsics"]).float()
    H, W = depth.shape
    valid = torch.zeros(H, W, dtype=torch.bool, device=depth.device)
    vh, vw = sample.get("valid_hw") or (H, W)
    valid[:vh, :vw] = True
    trusted = valid & (confidence >= 0.5) & (depth > 0)
    low = valid & ~trusted
    cell = max(3, round(min(vh, vw) / conf.planar_cells))
    dp = planar.plane_depth(depth, trusted, K[0], low, cell, conf.planar_edge)
    cand = dp > 0
    if not bool(cand.any()):
        out["planar"] = cand
        return out
    gray = C.to_gray(imgs)
    win = conf.windows[-1]
    if conf.planar_window == win and "photo" in out:  # pass 2 scored its winner already: no second warp
        hyp, ph_cur = dp[None], out["photo"]
    else:
        hyp, ph_cur = torch.stack([torch.where(cand, depth, torch.zeros_like(depth)), dp]), None
    ph = geometric.photometric(gray, K, E, hyp, conf.planar_window, conf.var_floor, conf.topk)
    ph_cur, ph_plane = (ph[0], ph[1]) if ph_cur is None else (ph_cur, ph[0])
    strict, pixel = geometric.agreement(dp, K, E, src_depths, conf.geo_px, conf.geo_rel)
    votes = strict.sum(0)
    take = cand & ((votes > 0) | (ph_plane >= ph_cur - conf.planar_margin))
    need = max(1, min(conf.geo_views, sum(d is not None for d in src_depths)))
    c_geo = geometric.vote_confidence(strict, pixel, need, conf.geo_pixel_vote)
    c_new = torch.where(c_geo > 0, c_geo, torch.full_like(confidence, conf.planar_conf))
    flat = out.get("flat")
    if flat is not None:
        # geometric.py gives no confidence where the reference window holds nothing above the
        # image's noise (a saturated background must not fuse): the plane may fill such pixels'
        # depth, but not their confidence.
        c_new = torch.where(flat, torch.zeros_like(c_new), c_new)
    out["depth"] = torch.where(take, dp, depth)
    out["confidence"] = torch.where(take, torch.maximum(c_new, confidence), confidence)
    out["planar"] = take
    return out


def refine(sample: dict, depth1: torch.Tensor, src_depths: list, conf: ClassicConf | None = None) -> dict:
    """Pass 2 of one prepared sample (geometric.refine): depth1 [H,W] the reference's pass-1 depth,
    src_depths per source [H,W] pass-1 depth at the sample's size (0 = none) or None."""
    conf = conf or ClassicConf()
    with _threads(conf.threads):
        out = geometric.refine(torch.as_tensor(sample["imgs"]), torch.as_tensor(sample["intrinsics"]).float(),
                               torch.as_tensor(sample["extrinsics"]).float(), depth1.float(),
                               [None if d is None else d.float() for d in src_depths], conf,
                               sample.get("valid_hw"))
        if conf.planar:
            out = complete_planar(sample, out, [None if d is None else d.float() for d in src_depths], conf)
    out = _mask_padding({"depth": out["depth"], "confidence": out["confidence"], "confidence_stages": []}, sample)
    return out


def predict(sample: dict, conf: ClassicConf | None = None) -> dict:
    """One prepared depth-stage sample -> {"depth", "confidence", "confidence_stages"} ([H,W] each).

    See docs/depth_backends.md: imgs [V,3,H,W] in [0,1] ref first, extrinsics [V,4,4],
    intrinsics [V,3,3], depth_range (dmin, dmax), normal [3,H,W] or None, valid_hw (h, w) optional.
    """
    conf = conf or ClassicConf()
    with _threads(conf.threads):
        out = estimate(torch.as_tensor(sample["imgs"]), torch.as_tensor(sample["extrinsics"]),
                       torch.as_tensor(sample["intrinsics"]), sample["depth_range"], conf,
                       None if sample.get("normal") is None else torch.as_tensor(sample["normal"]))
    return _mask_padding({"depth": out["depth"], "confidence": out["confidence"],
                          "confidence_stages": out["confidence_stages"]}, sample)


def conf_for(depth_conf) -> ClassicConf:
    """The ClassicConf of a depth-stage conf: `method_options`, and passes=1 for `classic-sweep`."""
    options = dict(getattr(depth_conf, "method_options", None) or {})
    if getattr(depth_conf, "method", None) == "classic-sweep":
        if options.get("passes", 1) != 1:
            raise GomvsError("--method classic-sweep is the one-pass method; drop the passes option")
        options["passes"] = 1
    return ClassicConf.from_options(options)


def make_backend(depth_conf, device: torch.device | None = None):
    """Depth-stage hook: build once per run, returns predict(sample) -> dict.

    Reads `method_options` (ClassicConf fields). The network's ndepths / interval ratios do not
    apply (the classic cascade sizes its own hypotheses). With passes=2 the callable also has
    ``refine(sample, depth1, src_depths) -> dict``: the stage runs predict on every view first, then
    refine on each with its sources' pass-1 depths (docs/depth_backends.md).
    """
    conf = conf_for(depth_conf)

    def _predict(sample: dict) -> dict:
        return predict(sample, conf)

    _predict.conf = conf
    if conf.passes == 2:
        _predict.refine = lambda sample, depth1, src_depths: refine(sample, depth1, src_depths, conf)
    return _predict
