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
from dataclasses import replace

import torch
import torch.nn.functional as F

from pipelines.errors import GomvsError

from . import cost as C
from . import geometric, patchmatch, planar
from .options import ClassicConf, conf_for
from .propagate import aggregate, normals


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


def _pass2_inputs(sample: dict, depth: torch.Tensor):
    """The sample as float tensors for the steps after pass 2: imgs [V,3,H,W], K [V,3,3], E [V,4,4],
    valid [H,W] (False on the stage's padding) and the real size (vh, vw)."""
    imgs = torch.as_tensor(sample["imgs"]).float()
    K, E = torch.as_tensor(sample["intrinsics"]).float(), torch.as_tensor(sample["extrinsics"]).float()
    H, W = depth.shape
    vh, vw = sample.get("valid_hw") or (H, W)
    valid = torch.zeros(H, W, dtype=torch.bool, device=depth.device)
    valid[:vh, :vw] = True
    return imgs, K, E, valid, (vh, vw)


@torch.inference_mode()
def complete_planar(sample: dict, out: dict, src_depths: list, conf: ClassicConf) -> dict:
    """Replace pass 2's unconfirmed depths by the plane of the confirmed ones around them (planar.py)
    where the plane is photometrically no worse, or a source agrees with it. out: geometric.refine's
    dict (depth, confidence [H,W]); returns it with both updated and "planar" [H,W] bool added."""
    depth, confidence = out["depth"], out["confidence"]
    imgs, K, E, valid, (vh, vw) = _pass2_inputs(sample, depth)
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
    if "flat" in out:
        # where the reference window holds nothing above the image's noise (a saturated background
        # must not fuse) the plane may fill the depth, but its confidence needs conf.flat_votes
        # strict votes (geometric.signal_gate)
        c_new = geometric.signal_gate(c_new, strict, out["flat"], out["clipped"], conf.flat_votes)
    out["depth"] = torch.where(take, dp, depth)
    out["confidence"] = torch.where(take, torch.maximum(c_new, confidence), confidence)
    out["planar"] = take
    return out


def extra_sources_seeing(depth: torch.Tensor, K: torch.Tensor, E: torch.Tensor, src_depths: list,
                         conf: ClassicConf, f: int) -> torch.Tensor | None:
    """[S,h,w] bool, the sources that may score each pixel in PatchMatch (None = all: extra_vis "all",
    or no source past the sweep's): the sweep's best `sweep_sources` everywhere, a later one where its
    own pass-1 depth confirms the depth within geo_px pixels (geometric.agreement: it sees that
    surface) at a pixel within `extra_reach` PatchMatch pixels (PatchMatch at 1/f), so that planes
    propagated into a hole the sweep left can still be scored by the view that sees it."""
    if conf.extra_vis == "all" or conf.sweep_sources <= 0 or len(src_depths) <= conf.sweep_sources:
        return None
    _, pixel = geometric.agreement(depth, K, E, src_depths, conf.geo_px, conf.geo_rel)
    r = conf.extra_reach * f
    if r > 0:
        pixel = F.max_pool2d(pixel[None].float(), 2 * r + 1, stride=1, padding=r)[0] > 0
    pixel[: conf.sweep_sources] = True
    return pixel


@torch.inference_mode()
def refine_planes(sample: dict, out: dict, depth1: torch.Tensor, src_depths: list, conf: ClassicConf) -> dict:
    """PatchMatch refinement (patchmatch.py) of pass 2's depth, normals from its closed form; the
    confidence is then recounted on the refined depth (geometric.view_votes)."""
    depth = out["depth"]
    imgs, K, E, valid, (vh, vw) = _pass2_inputs(sample, depth)
    H, W = depth.shape
    gray = C.to_gray(imgs)
    todo = valid & (depth > 0)
    f = conf.pm_factor
    while f == 0 or (conf.pm_factor == 0 and (vh // f) * (vw // f) > conf.pm_pixels):
        f = max(1, 2 * f)
    use = extra_sources_seeing(depth, K, E, src_depths, conf, f)
    if f == 1:
        pm = patchmatch.refine(gray, K, E, depth, normals(depth, K[0]), conf, src_depths, todo, use=use)
        d = torch.where(todo, pm["depth"], depth)
        taken = todo
    else:
        # PatchMatch at 1/f (low-res pixel i = full-res pixel f*i, as C.downsample), its planes
        # carried to every full-res pixel's ray, kept where a full-res window agrees no worse
        sub = (slice(None, None, f), slice(None, None, f))
        Kf = scale_K(K, f)
        pm = patchmatch.refine(C.downsample(gray, f), Kf, E, depth[sub], normals(depth[sub], Kf[0]),
                               conf, None if src_depths is None else [None if s is None else s[sub] for s in src_depths],
                               todo[sub], use=None if use is None else use[(slice(None),) + sub])
        up = patchmatch.upsample_planes(pm["depth"], pm["normal"], K[0], f, (H, W))
        taken = todo & (up > 0)
        up = torch.where(taken, up, depth)
        if conf.pm_check:
            ph = geometric.photometric(gray, K, E, torch.stack([depth, up]), conf.windows[-1], conf.var_floor,
                                       conf.topk)
            taken &= ph[1] >= ph[0] - conf.pm_margin
        d = torch.where(taken, up, depth)
    if conf.pm_max_cost < 2.0:
        # pixels that took a PatchMatch plane no window supports: no depth (one pm_check kept at the
        # sweep's depth is not judged by the low-res cost, which scored the rejected plane)
        sub = (slice(None, None, f), slice(None, None, f))
        bad = patchmatch.nearest_full_res((pm["cost"] > conf.pm_max_cost) & todo[sub], f, (H, W))
        d = torch.where(bad & taken, torch.zeros_like(d), d)
    out["depth"] = d
    # Votes as geometric.refine counts them, again without the view whose candidate pass 2 chose
    # (planar pixels: no proposer).
    owner = torch.tensor([0] + [j for j, s in enumerate(src_depths, 1) if s is not None], device=d.device)
    proposer = owner[out["choice"]]
    if "planar" in out:
        proposer = torch.where(out["planar"], torch.full_like(proposer, -1), proposer)
    strict, pixel = geometric.view_votes(d, depth1, K, E, src_depths, proposer, conf)
    need = max(1, min(conf.geo_views, sum(s is not None for s in src_depths)))
    c = geometric.vote_confidence(strict, pixel, need, conf.geo_pixel_vote) * (d > 0)
    out["confidence"] = geometric.signal_gate(c, strict, out["flat"], out["clipped"], conf.flat_votes) if "flat" in out else c
    out["pm_cost"] = pm["cost"]
    return out


def _distinct_sources(sample: dict, src_depths: list, keep: int) -> tuple[dict, list]:
    """The sample without repeats of a source after its first `keep` sources: the stage pads a view
    with fewer pair.txt sources than asked by repeating its first one (the network's fixed view
    count), and in pass 2 a repeat would vote twice. The first `keep` (pass 1's) stay as they are."""
    E, K = torch.as_tensor(sample["extrinsics"]), torch.as_tensor(sample["intrinsics"])
    views = [0]
    for j in range(1, E.shape[0]):
        if j > keep and any(torch.equal(E[j], E[i]) and torch.equal(K[j], K[i]) for i in views[1:]):
            continue
        views.append(j)
    if len(views) == E.shape[0]:
        return sample, src_depths
    pick = torch.tensor(views)
    out = {**sample, "imgs": torch.as_tensor(sample["imgs"])[pick], "extrinsics": E[pick], "intrinsics": K[pick]}
    return out, [src_depths[j - 1] for j in views[1:]]


def noise_floored(sample: dict, conf: ClassicConf) -> ClassicConf:
    """conf with var_floor lowered to (var_floor_sigma x the reference image's noise)^2 where that is
    lower (ClassicConf.var_floor_sigma); conf itself when var_floor_sigma is 0. Pass 1 and pass 2
    read the same reference image, so they use the same floor."""
    if conf.var_floor_sigma <= 0:
        return conf
    gray = C.to_gray(torch.as_tensor(sample["imgs"][:1]).float())
    sigma = geometric.noise_sigma(gray, sample.get("valid_hw"))
    return replace(conf, var_floor=min(conf.var_floor, (conf.var_floor_sigma * sigma) ** 2))


def refine(sample: dict, depth1: torch.Tensor, src_depths: list, conf: ClassicConf | None = None) -> dict:
    """Pass 2 of one prepared sample (geometric.refine): depth1 [H,W] the reference's pass-1 depth,
    src_depths per source [H,W] pass-1 depth at the sample's size (0 = none) or None."""
    conf = noise_floored(sample, conf or ClassicConf())
    sample, src_depths = _distinct_sources(sample, src_depths, conf.sweep_sources or len(src_depths))
    with _threads(conf.threads):
        out = geometric.refine(torch.as_tensor(sample["imgs"]), torch.as_tensor(sample["intrinsics"]).float(),
                               torch.as_tensor(sample["extrinsics"]).float(), depth1.float(),
                               [None if d is None else d.float() for d in src_depths], conf,
                               sample.get("valid_hw"))
        if conf.planar:
            out = complete_planar(sample, out, [None if d is None else d.float() for d in src_depths], conf)
        if conf.refine:
            out = refine_planes(sample, out, depth1.float(), [None if d is None else d.float() for d in src_depths], conf)
    out = _mask_padding({"depth": out["depth"], "confidence": out["confidence"], "confidence_stages": []}, sample)
    return out


def predict(sample: dict, conf: ClassicConf | None = None) -> dict:
    """One prepared depth-stage sample -> {"depth", "confidence", "confidence_stages"} ([H,W] each).

    See docs/depth_backends.md: imgs [V,3,H,W] in [0,1] ref first, extrinsics [V,4,4],
    intrinsics [V,3,3], depth_range (dmin, dmax), normal [3,H,W] or None, valid_hw (h, w) optional.
    With two passes the sweep uses the reference and its first `sweep_sources` sources (the best;
    0 = all), pass 2 all of them; the one-pass method sweeps every source.
    """
    conf = noise_floored(sample, conf or ClassicConf())
    # Only a two-pass method sweeps a subset: the one-pass sweep (classic-sweep) is the whole method.
    n = 1 + conf.sweep_sources if conf.sweep_sources > 0 and conf.passes > 1 else None
    with _threads(conf.threads):
        out = estimate(torch.as_tensor(sample["imgs"])[:n], torch.as_tensor(sample["extrinsics"])[:n],
                       torch.as_tensor(sample["intrinsics"])[:n], sample["depth_range"], conf,
                       None if sample.get("normal") is None else torch.as_tensor(sample["normal"]))
    return _mask_padding({"depth": out["depth"], "confidence": out["confidence"],
                          "confidence_stages": out["confidence_stages"]}, sample)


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
        if conf.recount != "off":  # a third pass (recount.py): confidence from the neighbours' final maps
            from .recount import recount_sample

            def _recount(sample: dict, depth, confidence, nbs: list) -> dict:
                with _threads(conf.threads):
                    return recount_sample(sample, depth, confidence, nbs, conf)

            _predict.recount = _recount
    return _predict
