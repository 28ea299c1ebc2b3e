"""Pass 2 of the training-free method: multi-view geometric consistency (ACMM-style).

Pass 1 (mvs.estimate) gives every view a photometric depth map. Pass 2 revisits one reference view
knowing its sources' pass-1 depths:

1. candidates: the reference's own pass-1 depth, plus each source's pass-1 depth carried into the
   reference (forward splat, z-buffered). Where the reference's own sweep failed (too few sources
   saw it, a dark or flat patch) a source that saw the surface proposes it (ACMM's propagation of
   hypotheses between views, with whole views as the neighbours);
2. each candidate is scored photometrically (windowed ZNCC, mean of the best-k sources, as pass 1)
   plus `geo_weight` per source whose depth agrees with it (forward-backward check: reprojection
   error under `geo_px` pixels and relative depth difference under `geo_rel`), and the best wins;
3. a short local sweep around the winner (3 hypotheses, parabola) restores sub-step precision;
4. confidence = geometric consistency: the votes of the sources (and of the reference's own pass-1
   depth) that agree with the final depth, except the one whose candidate won (it agrees with
   itself trivially); `geo_views` votes give full confidence. A strict vote agrees within `geo_px`
   pixels and `geo_rel` of depth; a source within `geo_px` pixels only counts `geo_pixel_vote`
   (on a narrow video baseline 1 % of depth is a fraction of a pixel of parallax, finer than
   blurred frames match). It means "the other views saw the same surface here", so correct depth
   on dark, low-contrast surfaces keeps it and a photometrically good but wrong depth
   (repetitive texture) loses it;
5. except where the pixel holds no signal of its own (`no_signal`): the reference window is flatter
   than the image's noise, where a ZNCC is meaningless and views "agree" only by sharing a prior
   or a neighbour's depth (on real DTU photos, 50-95 % of the confident pixels outside the object
   masks lay on a saturated or flat background), or the pixel is clipped, where the window's
   texture is its neighbours' and carries their depth outwards. The flat test is relative to each
   image's own noise, so a dark or low-contrast surface whose texture stands above its noise keeps
   its depth. A flat window keeps its confidence where `flat_votes` views confirm its depth strictly
   (:func:`signal_gate`): the sweep's coarse stages and the planes through the textured surroundings
   find a near-textureless ground's depth, and independent views agreeing on it is the evidence.

Every step is a pure function of (sample, source depth maps): deterministic, no random numbers.
Shapes: S sources, N candidates, h x w the reference resolution (all maps at the sample's size).
"""

from __future__ import annotations

import torch

from . import cost as C
from . import native


def _backproject(depth: torch.Tensor, K: torch.Tensor, E: torch.Tensor) -> torch.Tensor:
    """World points [3, *depth.shape] of every pixel of the camera (K [3,3], E world->cam [4,4])."""
    h, w = depth.shape[-2:]
    ray = C.pixel_rays(K, h, w)  # [3,h,w]
    Ei = torch.linalg.inv(E)
    pc = ray.view(3, *([1] * (depth.dim() - 2)), h, w) * depth.unsqueeze(0)
    return torch.einsum("ij,j...->i...", Ei[:3, :3], pc) + Ei[:3, 3].view(3, *([1] * depth.dim()))


def _project(X: torch.Tensor, K: torch.Tensor, E: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """World points [3,...] -> (x, y, z) pixel coordinates and depth in the camera K, E."""
    pc = torch.einsum("ij,j...->i...", E[:3, :3], X) + E[:3, 3].view(3, *([1] * (X.dim() - 1)))
    z = pc[2]
    zs = z.clamp(min=1e-9)
    uv = torch.einsum("ij,j...->i...", K[:2], pc)
    return uv[0] / zs, uv[1] / zs, z


def _nearest(img: torch.Tensor, x: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """img [h,w] at rounded (x, y) (any shape); returns (values, inside mask)."""
    h, w = img.shape
    xi, yi = torch.round(x).long(), torch.round(y).long()
    inside = (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
    idx = (yi.clamp(0, h - 1) * w + xi.clamp(0, w - 1))
    return img.reshape(-1)[idx.reshape(-1)].view(x.shape) * inside, inside


def _trip_setup(cand: torch.Tensor, K: torch.Tensor, E: torch.Tensor, src_depths: list[torch.Tensor | None]):
    """Per available source j (0-based): (j, its depth map, a [3,h,w], b [3], M [3,3], c [3]) with
    the source pixel a * cand + b (homogeneous) and the point carried back M [u, v, 1] ds + c; in
    double, then the candidates' dtype (the torch path and the C kernel take the same floats)."""
    N, h, w = cand.shape
    K, E = K.double(), E.double()
    ray = C.pixel_rays(K[0], h, w).to(cand.dtype)  # [3,h,w]
    Ei = torch.linalg.inv(E[0])
    for j, dj in enumerate(src_depths, start=1):
        if dj is None:
            continue
        rel_T = E[j] @ Ei  # ref camera -> source camera
        R, t = rel_T[:3, :3], rel_T[:3, 3]
        a = torch.einsum("ij,jhw->ihw", (K[j] @ R).to(cand.dtype), ray)  # [3,h,w]
        b = (K[j] @ t).to(cand.dtype)
        # back: X_ref = R^T (ds K_j^-1 [u,v,1] - t), pixel = K_ref X_ref
        M = (K[0] @ R.T @ torch.linalg.inv(K[j])).to(cand.dtype)
        c = (-(K[0] @ R.T @ t)).to(cand.dtype)
        yield j - 1, dj, a, b, M, c


def _round_trips(cand: torch.Tensor, K: torch.Tensor, E: torch.Tensor, src_depths: list[torch.Tensor | None]):
    """Forward-backward round trip of candidate depths through each available source.

    Yields (j, err2, dz, ok) per source j (0-based): err2 [N,h,w] the squared reprojection error in
    reference pixels, dz [N,h,w] the back-projected depth minus the candidate, ok [N,h,w] where the
    source saw the point. See :func:`consistency`.
    """
    N, h, w = cand.shape
    ys, xs = torch.meshgrid(torch.arange(h, dtype=cand.dtype, device=cand.device),
                            torch.arange(w, dtype=cand.dtype, device=cand.device), indexing="ij")
    for j, dj, a, b, M, c in _trip_setup(cand, K, E, src_depths):
        hx, hy, hz = (a[i] * cand + b[i] for i in range(3))  # homogeneous source pixel, [N,h,w]
        zs = hz.clamp(min=1e-9)
        u, v = hx / zs, hy / zs
        ds, inside = _nearest(dj, u, v)
        ok = inside & (ds > 0) & (hz > 0) & (cand > 0)
        gx, gy, gz = (ds * (M[i, 0] * u + M[i, 1] * v + M[i, 2]) + c[i] for i in range(3))
        gzs = gz.clamp(min=1e-9)
        yield j, (gx / gzs - xs) ** 2 + (gy / gzs - ys) ** 2, gz - cand, ok


def _trip_codes(cand: torch.Tensor, K: torch.Tensor, E: torch.Tensor, src_depths: list[torch.Tensor | None],
                px: float, rel: float) -> torch.Tensor | None:
    """The round trips in C (geo_kernels.c, same arithmetic): [S,N,h,w] uint8, bit 0 = within `px`
    pixels (the source saw the point), bit 1 = also within `rel` of depth; None without the kernel
    (not CPU float32, no compiler, GOMVS_NATIVE=0)."""
    lib = native.geo_lib() if cand.device.type == "cpu" and cand.dtype == torch.float32 else None
    if lib is None:
        return None
    N, h, w = cand.shape
    out = torch.zeros(len(src_depths), N, h, w, dtype=torch.uint8)
    cand = cand.contiguous()
    for j, dj, a, b, M, c in _trip_setup(cand, K, E, src_depths):
        dj = dj.float().contiguous()
        a, b, M, c = a.contiguous(), b.contiguous(), M.contiguous(), c.contiguous()
        lib.round_trip(cand.data_ptr(), N, h, w, a.data_ptr(), b.data_ptr(), dj.data_ptr(), dj.shape[0],
                       dj.shape[1], M.data_ptr(), c.data_ptr(), float(px * px), float(rel), out[j].data_ptr())
    return out


def consistency(cand: torch.Tensor, K: torch.Tensor, E: torch.Tensor, src_depths: list[torch.Tensor | None],
                px: float, rel: float) -> torch.Tensor:
    """Which sources agree with each candidate depth: [S,N,h,w] bool (all False for a None source).

    cand [N,h,w] reference depths (0 = none); K [V,3,3], E [V,4,4] (reference first); src_depths:
    per source [h,w] pass-1 depth at the sample's resolution (0 = none) or None (not available).
    Forward-backward: the candidate's point is projected into the source, the source's depth at that
    pixel back-projected and projected into the reference again; it agrees when it lands within `px`
    pixels of where it started and its depth is within `rel` of the candidate's. The source's depth
    is back-projected at the projected point itself (not the rounded pixel), so the round trip
    measures depth disagreement rather than rounding.
    """
    codes = _trip_codes(cand, K, E, src_depths, px, rel)
    if codes is not None:
        return codes >= 2
    out = torch.zeros(len(src_depths), *cand.shape, dtype=torch.bool, device=cand.device)
    for j, err2, dz, ok in _round_trips(cand, K, E, src_depths):
        out[j] = ok & (err2 < px * px) & (dz.abs() < rel * cand)
    return out


def agreement(depth: torch.Tensor, K: torch.Tensor, E: torch.Tensor, src_depths: list[torch.Tensor | None],
              px: float, rel: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Per source, whether it confirms depth [h,w]: (strict [S,h,w], pixel [S,h,w]) bool.

    strict: round trip within ``px`` pixels and ``rel`` relative depth (:func:`consistency`);
    pixel: within ``px`` pixels only. The round trip's pixel error is the depth disagreement seen
    as parallax in that source: on a wide baseline 1 px is well under 1 % of depth, so the two agree;
    on a narrow one (video: 13-60 px of parallax per unit log-depth on the HoloLens frames) 1 %
    of depth is a fraction of a pixel, finer than blurred frames match, and only the pixel test
    says whether the views saw the same surface.
    """
    codes = _trip_codes(depth[None], K, E, src_depths, px, rel)
    if codes is not None:
        return codes[:, 0] >= 2, codes[:, 0] >= 1
    strict = torch.zeros(len(src_depths), *depth.shape, dtype=torch.bool, device=depth.device)
    pixel = torch.zeros_like(strict)
    for j, err2, dz, ok in _round_trips(depth[None], K, E, src_depths):
        pixel[j] = ok[0] & (err2[0] < px * px)
        strict[j] = pixel[j] & (dz[0].abs() < rel * depth)
    return strict, pixel


def vote_confidence(strict: torch.Tensor, pixel: torch.Tensor, need: int, pixel_weight: float) -> torch.Tensor:
    """Confidence [h,w] in [0,1] from the votes of the views that confirm a depth ([S',h,w] bool each):
    a strict vote counts 1, a vote within the pixel tolerance only counts ``pixel_weight``; ``need``
    votes give full confidence. With the fusion threshold 0.4 and need 2, one strict or two pixel
    votes make a depth confident."""
    n = strict.sum(0).float() + pixel_weight * (pixel & ~strict).sum(0).float()
    return n.clamp(max=need) / need


def view_votes(depth: torch.Tensor, depth1: torch.Tensor, K: torch.Tensor, E: torch.Tensor,
               src_depths: list[torch.Tensor | None], proposer: torch.Tensor, conf) -> tuple[torch.Tensor, torch.Tensor]:
    """The votes for depth [h,w]: (strict, pixel), each [1+S,h,w] bool, index 0 the reference's own
    pass-1 depth1 and j source j (:func:`agreement`), without the view that proposed each pixel's
    depth (proposer [h,w], its index; -1 = none): it agrees with itself trivially. The reference's
    own depth has no parallax to itself, so it can only vote strictly."""
    strict, pixel = agreement(depth, K, E, src_depths, conf.geo_px, conf.geo_rel)
    own = ((depth - depth1).abs() < conf.geo_rel * depth)[None]
    mine = torch.arange(1 + strict.shape[0], device=depth.device).view(-1, 1, 1) != proposer
    return torch.cat([own, strict], 0) & mine, torch.cat([own, pixel], 0) & mine


def splat(src_depth: torch.Tensor, K_src: torch.Tensor, E_src: torch.Tensor, K_ref: torch.Tensor,
          E_ref: torch.Tensor, h: int, w: int) -> torch.Tensor:
    """A source's depth map [hs,ws] carried into the reference view: [h,w] z-depths (0 = none).

    Each source pixel's point lands on the reference pixel nearest to its projection (at most half
    a pixel off, so a slanted surface's depth stays within half a pixel's depth gradient; the local
    sweep of refine() removes the rest); the nearest surface wins (z-buffer via scatter_reduce amin,
    order-independent, so deterministic). Where the source is magnified some pixels stay empty.
    """
    X = _backproject(src_depth, K_src, E_src).reshape(3, -1)
    keep = src_depth.reshape(-1) > 0
    x, y, z = _project(X[:, keep], K_ref, E_ref)
    big = torch.finfo(z.dtype).max
    buf = torch.full((h * w,), big, dtype=z.dtype, device=z.device)
    xi, yi = torch.round(x).long(), torch.round(y).long()
    ok = (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h) & (z > 0)
    buf.scatter_reduce_(0, (yi * w + xi)[ok], z[ok], reduce="amin")
    return torch.where(buf < big, buf, torch.zeros_like(buf)).view(h, w)


# 8-bit quantisation alone leaves noise of one step / sqrt(12): no image is cleaner than that.
_QUANT_SIGMA = 1.0 / (255.0 * 12.0 ** 0.5)


def clipped_pixels(gray: torch.Tensor) -> torch.Tensor:
    """Pixels at the ends of the 8-bit range (black or saturated), same shape as gray: the sensor
    cut their intensity off, so they carry no signal of their own."""
    return (gray >= 1.0 - 0.5 / 255) | (gray <= 0.5 / 255)


def noise_sigma(gray: torch.Tensor, valid_hw: tuple[int, int] | None = None) -> float:
    """Robust noise standard deviation of one luma image [1,1,h,w] (intensities in [0,1]).

    The separable second difference [1,-2,1] x [1,-2,1] (Immerkaer's kernel, gain 6 on white
    noise) cancels smooth shading; the median absolute response (x 1.4826, Gaussian MAD) ignores
    the minority of pixels on texture edges. Clipped pixels (black or saturated, whose noise the
    sensor cut off) are left out, else a large saturated background would pull the median to 0;
    so is the stage's padding (``valid_hw``). Floored at 8-bit quantisation noise.
    """
    if valid_hw is not None:
        gray = gray[..., : valid_hw[0], : valid_hw[1]]
    k = gray.new_tensor([1.0, -2.0, 1.0])
    r = torch.nn.functional.conv2d(gray, (k[:, None] * k[None, :]).view(1, 1, 3, 3)) / 6.0
    clipped = torch.nn.functional.max_pool2d(clipped_pixels(gray).float(), 3, stride=1) > 0  # the response's support
    r = r[~clipped]
    return max(float(1.4826 * r.abs().median()) if r.numel() else 0.0, _QUANT_SIGMA)


def flat_windows(gray: torch.Tensor, window: int, valid_hw: tuple[int, int] | None = None) -> torch.Tensor:
    """[h,w] bool: the reference's window (side ``window``) has a standard deviation under the
    image's noise sigma, i.e. nothing a ZNCC could match (a pure-noise window reaches sigma;
    clipped or quantised-flat windows stay below it). gray [1,1,h,w]."""
    _, var = C.ref_stats(gray, window)
    return var < noise_sigma(gray, valid_hw) ** 2


def photometric(gray: torch.Tensor, K: torch.Tensor, E: torch.Tensor, hyp: torch.Tensor, window: int,
                var_floor: float, topk: int, hidden: torch.Tensor | None = None) -> torch.Tensor:
    """ZNCC of candidate depths hyp [N,h,w] (fronto-parallel windows, best-k sources): [N,h,w].
    hidden [S,N,h,w] bool or None: sources that take no part in a candidate's best-k, as if it fell
    outside them."""
    warped, valid = C.warp_sources(gray[1:], K[0], E[0], K[1:], E[1:], hyp.clamp(min=1e-6))
    if hidden is not None:
        valid &= ~hidden
    sim = C.zncc_volume(gray[:1], warped, valid, window, var_floor)
    return torch.where(hyp > 0, C.best_k_mean(sim, topk), hyp.new_tensor(-1.0))


def no_signal(gray: torch.Tensor, window: int, valid_hw: tuple[int, int] | None = None) -> torch.Tensor:
    """[h,w] bool: pixels whose depth no match can support, so they get no confidence: the window is
    flatter than the image's noise (:func:`flat_windows`), or the pixel itself is clipped. A clipped
    pixel next to an edge (a saturated background beside an object) still has a textured window,
    but that texture is its neighbours': the window's match carries the neighbours' depth outwards
    (foreground fattening). On DTU scan 24 at 400x300, 10 % of the fused points outside the object
    masks came from clipped pixels and 0.2 % of those inside."""
    return flat_windows(gray, window, valid_hw) | clipped_pixels(gray)[0, 0]


def signal_gate(confidence: torch.Tensor, strict: torch.Tensor, flat: torch.Tensor, clipped: torch.Tensor,
                flat_votes: int) -> torch.Tensor:
    """Confidence [h,w] where the reference pixel carries no signal of its own: a clipped pixel gets
    none; a flat window (:func:`flat_windows`) keeps its confidence only where at least
    ``flat_votes`` views confirm its depth strictly (strict [S',h,w] bool; 0 = never, the rule
    before). On a near-textureless ground the sweep still finds the right depth from the coarse
    stages and the plane through its textured surroundings, and the other views' independent
    maps then agree on it; a window's own texture is not the only evidence a depth is right."""
    if flat_votes <= 0:
        return confidence * ~(flat | clipped)
    weak = clipped | (flat & (strict.sum(0) < flat_votes))
    return torch.where(weak, torch.zeros_like(confidence), confidence)


@torch.inference_mode()
def refine(imgs: torch.Tensor, K: torch.Tensor, E: torch.Tensor, depth1: torch.Tensor,
           src_depths: list[torch.Tensor | None], conf, valid_hw: tuple[int, int] | None = None) -> dict:
    """Pass 2 for one reference view.

    imgs [V,3,h,w] in [0,1] (reference first), K [V,3,3], E [V,4,4], depth1 [h,w] the reference's
    pass-1 depth, src_depths per source [h,w] or None; conf: ClassicConf (geo_* fields, window,
    var_floor, topk); valid_hw (h, w) of the real pixels (the rest is padding) or None.
    Returns depth [h,w], confidence [h,w] in [0,1] and diagnostics.
    """
    V, _, h, w = imgs.shape
    gray = C.to_gray(imgs.float())
    owner = [0] + [j for j, d in enumerate(src_depths, 1) if d is not None]  # who proposed each candidate
    cand = torch.stack([depth1] + [splat(src_depths[j - 1], K[j], E[j], K[0], E[0], h, w) for j in owner[1:]])
    win = conf.windows[-1]
    agree = consistency(cand, K, E, src_depths, conf.geo_px, conf.geo_rel)
    hidden = None
    if conf.extra_vis == "confirm" and 0 < conf.sweep_sources < len(src_depths):
        # A source past the sweep's scores a candidate only where its own pass-1 depth confirms it:
        # with more sources, the best-k of more windows that show some other surface (or where that
        # view's sweep failed) too often beats the true depth on weak texture (ClassicConf.extra_vis).
        hidden = ~agree
        hidden[: conf.sweep_sources] = False
    photo = photometric(gray, K, E, cand, win, conf.var_floor, conf.topk, hidden)
    geo = agree.sum(0)
    score = photo + conf.geo_weight * geo.clamp(max=conf.geo_views).float()
    if conf.extra_margin > 0 and conf.sweep_sources > 0:
        # a source past the sweep's proposes only where it beats the others by a margin (ClassicConf)
        extra = torch.tensor([j > conf.sweep_sources for j in owner], device=score.device).view(-1, 1, 1)
        score = score - conf.extra_margin * extra
    score = torch.where(cand > 0, score, score.new_tensor(-1e9))
    best = score.argmax(0, keepdim=True)
    depth = cand.gather(0, best)[0]
    photo_best = photo.gather(0, best)[0]
    if conf.geo_step > 0:
        # local sweep around the winner: the splatted candidates sit up to half a pixel off their point
        step = conf.geo_step * depth
        lin = torch.tensor([-1.0, 0.0, 1.0], dtype=depth.dtype, device=depth.device).view(3, 1, 1)
        hyp = depth + lin * step
        ph = photometric(gray, K, E, torch.where(depth > 0, hyp, torch.zeros_like(hyp)), win, conf.var_floor, conf.topk)
        sm, s0, sp = ph.unbind(0)
        denom = sm - 2 * s0 + sp
        ok = (denom < -1e-6) & (s0 >= sm) & (s0 >= sp)
        off = torch.where(ok, 0.5 * (sm - sp) / denom.clamp(max=-1e-6), torch.zeros_like(s0)).clamp(-1, 1)
        depth = torch.where(depth > 0, depth + off * step, depth)
        photo_best = torch.maximum(s0, torch.maximum(sm, sp))
    # Votes: the sources, and the reference's own pass-1 depth, that agree with the final depth;
    # the one that proposed the winning candidate does not vote (it agrees with itself trivially).
    proposer = torch.tensor(owner, device=depth.device)[best[0]]  # [h,w]
    strict, pixel = view_votes(depth, depth1, K, E, src_depths, proposer, conf)
    n_agree = strict.sum(0)
    avail = sum(d is not None for d in src_depths)
    need = max(1, min(conf.geo_views, avail))
    flat, clipped = flat_windows(gray[:1], win, valid_hw), clipped_pixels(gray[:1])[0, 0]
    confidence = signal_gate(vote_confidence(strict, pixel, need, conf.geo_pixel_vote) * (depth > 0),
                             strict, flat, clipped, conf.flat_votes)
    return {"depth": depth, "confidence": confidence, "agree": n_agree, "choice": best[0],
            "photo": photo_best, "flat": flat, "clipped": clipped}
