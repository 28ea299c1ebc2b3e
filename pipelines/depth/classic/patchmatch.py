"""ACMM-style PatchMatch refinement of a depth map (the last step of pass 2).

The sweep (mvs.estimate) and pass 2 (geometric.refine, planar.py) leave depth that is right to a
few per cent but coarse: its windows are fronto-parallel and its hypotheses a short list per pixel.
Here every pixel carries a plane (depth d and camera-frame normal n), scored by a slanted window:
the window's pixels q are mapped into each source through the plane-induced homography of the
pixel's plane (d_q = d (n.r_p) / (n.r_q) along q's ray r_q, then projected). Following ACMM
(Xu & Tao 2019) and its view selection (ACMH):

1. checkerboard: the pixels of one colour are updated at a time from the other colour's planes;
2. propagation: in each of 4 directions, the neighbour plane (of the other colour, along a line of
   `pm_reach` pixels) with the lowest current cost is a candidate (ACMM's adaptive checkerboard,
   with lines for its V-shaped and long regions);
3. multi-hypothesis view selection: a source counts for a pixel when it matches several of these
   candidates well (cost < `pm_good`) and few badly (> `pm_bad`); its weight is the mean
   likelihood exp(-c^2 / 2 beta^2) over the good ones. The weighted mean of the per-source costs
   ranks all candidates, so occluded or unrelated sources drop out per pixel;
4. refinement: the winner against a perturbed depth, a perturbed normal, both, and a random plane
   nearby; the perturbation ranges halve every iteration;
5. optional geometric term (ACMM's multi-scale geometric consistency, `pm_geo`): + lambda times
   the forward-backward reprojection error (pixels, capped) against the sources' depth maps.

Cost per source = 1 - ZNCC of the bilateral-weighted slanted window (in [0, 2]; 2 where the
centre leaves the source). Random numbers come from a generator with a fixed seed: the result is
a pure function of the inputs (on one device). Plain tensor code, same on CPU and CUDA.
Shapes: S sources, N pixels of one colour (flattened), h x w the reference resolution.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from . import native

_DIRS = ((0, -1), (0, 1), (-1, 0), (1, 0))  # (dy, dx): up, down, left, right


# Pixels per tile of pm_kernels.c (its TILE): plane_cost's scratch holds 3 x this floats. Change both together.
PM_TILE = 256

def _window(side: int, stride: int) -> list[tuple[int, int]]:
    r = side // 2
    return [(dy * stride, dx * stride) for dy in range(-r, r + 1) for dx in range(-r, r + 1)]


class _Colour:
    """Everything about one checkerboard colour's pixels that no hypothesis changes."""

    def __init__(self, idx: torch.Tensor, gray: torch.Tensor, K: torch.Tensor, E: torch.Tensor,
                 offsets, sigma_c: float, sigma_s: float, eps: float):
        V, _, h, w = gray.shape
        self.idx, self.eps, self.S = idx, eps, V - 1
        self.offsets, self.c_args = list(offsets), None  # c_args: the C kernel's tensors (built once)
        self.y, self.x = (idx // w).to(gray.dtype), (idx % w).to(gray.dtype)
        Ki = torch.linalg.inv(K[0])
        self.ray = Ki[:, 0:1] * self.x + Ki[:, 1:2] * self.y + Ki[:, 2:3]  # [3,N]
        self.step = (Ki[0, 0], Ki[1, 1])  # ray change per pixel in x and y (no skew)
        # window rows: offsets grouped by dy, so one row of samples is one grid_sample call
        self.rows = {}
        for dy, dx in offsets:
            self.rows.setdefault(dy, []).append(dx)
        ref = gray[0, 0].reshape(-1)
        ic = ref[idx]
        dy = torch.tensor([o[0] for o in offsets], dtype=gray.dtype, device=gray.device)[:, None]
        dx = torch.tensor([o[1] for o in offsets], dtype=gray.dtype, device=gray.device)[:, None]
        qy, qx = self.y + dy, self.x + dx  # [O,N]
        inside = (qx >= 0) & (qx <= w - 1) & (qy >= 0) & (qy <= h - 1)
        iq = ref[(qy.clamp(0, h - 1) * w + qx.clamp(0, w - 1)).long()]
        wt = torch.exp(-(iq - ic) ** 2 / (2 * sigma_c ** 2) - (dx * dx + dy * dy) / (2 * sigma_s ** 2)) * inside
        wt = wt / wt.sum(0)  # [O,N], sums to 1 per pixel (the centre always counts)
        self.wt, self.wi = wt, wt * iq
        self.mI = self.wi.sum(0)
        self.varI = ((wt * iq * iq).sum(0) - self.mI ** 2).clamp(min=0) + eps
        # Plane-induced homography into source j, grid_sample's normalisation folded in (Nrm):
        # hom(q) = G_j [x_q, y_q, 1] + b_j (n.r_q) / (d (n.r_p)) for q on the plane through
        # depth d along r_p with normal n (X_src = R X + t (n.X) / (n.X_p)).
        hs, ws = gray.shape[-2:]
        Nrm = torch.tensor([[2.0 / max(ws - 1, 1), 0, -1], [0, 2.0 / max(hs - 1, 1), -1], [0, 0, 1]],
                           dtype=K.dtype, device=K.device)
        rel = E[1:] @ torch.linalg.inv(E[0])
        G = Nrm @ K[1:] @ rel[:, :3, :3] @ Ki  # [S,3,3]
        # component-first layout [3,S,X,N] keeps the pixel axis innermost (fast broadcasts)
        pix = torch.stack([self.x, self.y, torch.ones_like(self.x)])
        self.G0 = torch.einsum("sij,jn->isn", G, pix).unsqueeze(2)  # [3,S,1,N]
        self.Gx, self.Gy = G[:, :, 0].T[:, :, None, None], G[:, :, 1].T[:, :, None, None]  # [3,S,1,1]
        self.b = (Nrm @ K[1:] @ rel[:, :3, 3:])[..., 0].T[:, :, None, None]  # [3,S,1,1]


def plane_cost(col: _Colour, src: torch.Tensor, d: torch.Tensor, n: torch.Tensor,
               use_native: bool = True) -> torch.Tensor:
    """Per-source slanted-window cost of one plane per pixel: [S,N] in [0, 2].

    src [S,1,h,w] source luma, d [N] depth at the pixel, n [3,N] unit camera-frame normal.
    On CPU in float32 the C kernel (native.py) computes it when it builds, else this torch code."""
    nr = (n * col.ray).sum(0)  # n . r_p
    nr = torch.where(nr.abs() < 1e-9, torch.full_like(nr, -1e-9), nr)
    fx, fy = col.step
    inv_dnr = 1.0 / (d * nr)  # [N]
    h0 = col.G0 + col.b / d  # [3,S,1,N] homogeneous source point of the centre
    hx = col.Gx + col.b * (n[0] * fx * inv_dnr)  # its change per pixel in x and y
    hy = col.Gy + col.b * (n[1] * fy * inv_dnr)
    S, N = h0.shape[1], h0.shape[3]
    lib = (native.lib() if use_native and d.device.type == "cpu" and d.dtype == torch.float32
           and min(src.shape[-2:]) >= 2 else None)
    if lib is not None:
        return _plane_cost_c(lib, col, src, d, h0[:, :, 0], hx.expand(3, S, 1, N)[:, :, 0], hy.expand(3, S, 1, N)[:, :, 0])
    sJ = torch.zeros(S, N, dtype=d.dtype, device=d.device)
    sJJ, sIJ = torch.zeros_like(sJ), torch.zeros_like(sJ)
    o = 0
    for dy, dxs in col.rows.items():
        dx = torch.tensor(dxs, dtype=d.dtype, device=d.device).view(1, 1, -1, 1)
        hom = torch.addcmul(h0 + dy * hy, dx, hx)  # [3,S,X,N]
        z = hom[2].clamp_(min=1e-9)
        grid = torch.empty(hom.shape[1:] + (2,), dtype=d.dtype, device=d.device)  # [S,X,N,2]
        torch.div(hom[0], z, out=grid[..., 0])
        torch.div(hom[1], z, out=grid[..., 1])
        J = F.grid_sample(src, grid, mode="bilinear", padding_mode="border", align_corners=True)[:, 0]  # [S,X,N]
        wt, wi = col.wt[o:o + len(dxs)], col.wi[o:o + len(dxs)]
        Jw = J * wt
        sJ += Jw.sum(1)
        sJJ += (Jw * J).sum(1)
        sIJ += (J * wi).sum(1)
        o += len(dxs)
    var_j = (sJJ - sJ * sJ).clamp(min=0)
    ncc = (sIJ - col.mI * sJ) / torch.sqrt(col.varI * (var_j + col.eps))
    c = 1 - ncc.clamp(-1, 1)
    z0 = h0[2, :, 0]
    g0 = h0[:2, :, 0] / z0.clamp(min=1e-9)
    valid = (z0 > 1e-9) & (g0.abs() <= 1).all(0) & (d > 0)
    return torch.where(valid, c, torch.full_like(c, 2.0))


def _plane_cost_c(lib, col: _Colour, src, d, h0, hx, hy) -> torch.Tensor:
    """plane_cost in C (pm_kernels.c): h0, hx, hy [3,S,N] as plane_cost builds them."""
    S, N = h0.shape[1], h0.shape[2]
    h, w = src.shape[-2:]
    if col.c_args is None:
        off = torch.tensor(col.offsets, dtype=torch.float32)
        col.c_args = (off[:, 0].contiguous(), off[:, 1].contiguous(), col.wt.contiguous(),
                      col.wi.contiguous(), col.mI.contiguous(), col.varI.contiguous())
    dy, dx, wt, wi, mI, varI = col.c_args
    srcc = src.reshape(S, h, w).contiguous()
    h0, hx, hy, d = h0.contiguous(), hx.contiguous(), hy.contiguous(), d.contiguous()
    out, buf = torch.empty(S, N, dtype=torch.float32), torch.empty(3 * PM_TILE, dtype=torch.float32)
    ptr = lambda t: t.data_ptr()  # noqa: E731
    lib.plane_cost(ptr(srcc), S, h, w, N, ptr(h0), ptr(hx), ptr(hy), dy.numel(), ptr(dy), ptr(dx),
                   ptr(wt), ptr(wi), ptr(mI), ptr(varI), float(col.eps), ptr(d), ptr(out), ptr(buf))
    return out


def geo_error(col: _Colour, d: torch.Tensor, K: torch.Tensor, E: torch.Tensor, src_depths: list,
              cap: float) -> torch.Tensor:
    """Forward-backward reprojection error (pixels, capped at `cap`) of depth d [N] against each
    source's depth map: [S,N] (cap where a source has no map or no depth there)."""
    out = torch.full((col.S, d.shape[0]), cap, dtype=d.dtype, device=d.device)
    X = col.ray * d  # [3,N] ref camera
    Ei = torch.linalg.inv(E[0])
    for j, dj in enumerate(src_depths, start=1):
        if dj is None:
            continue
        hs, ws = dj.shape
        T = E[j] @ Ei
        pc = T[:3, :3] @ X + T[:3, 3:]
        z = pc[2].clamp(min=1e-9)
        u, v = K[j, 0, 0] * pc[0] / z + K[j, 0, 2], K[j, 1, 1] * pc[1] / z + K[j, 1, 2]
        ui, vi = torch.round(u).long(), torch.round(v).long()
        inside = (ui >= 0) & (ui < ws) & (vi >= 0) & (vi < hs) & (pc[2] > 0)
        ds = dj.reshape(-1)[(vi.clamp(0, hs - 1) * ws + ui.clamp(0, ws - 1))]
        Kj_inv = torch.linalg.inv(K[j])
        Xs = (Kj_inv[:, 0:1] * u + Kj_inv[:, 1:2] * v + Kj_inv[:, 2:3]) * ds  # [3,N] source camera
        Ti = torch.linalg.inv(T)
        Xr = Ti[:3, :3] @ Xs + Ti[:3, 3:]
        zr = Xr[2].clamp(min=1e-9)
        xr, yr = K[0, 0, 0] * Xr[0] / zr + K[0, 0, 2], K[0, 1, 1] * Xr[1] / zr + K[0, 1, 2]
        err = torch.sqrt((xr - col.x) ** 2 + (yr - col.y) ** 2)
        ok = inside & (ds > 0) & (Xr[2] > 0)
        out[j - 1] = torch.where(ok, err.clamp(max=cap), out[j - 1])
    return out


def view_weights(costs: torch.Tensor, good: float, bad: float, beta: float, n_good: int = 2,
                 n_bad: int = 3, use: torch.Tensor | None = None, gap: float = 0.0) -> torch.Tensor:
    """ACMH's multi-hypothesis view selection. costs [C,S,N] per-source costs of C candidate planes
    (the propagated ones) -> weights [S,N]: a source is used where more than n_good candidates match
    it better than `good` and fewer than n_bad worse than `bad`; its weight is the mean likelihood of
    its good matches. Where no source qualifies every source gets weight 1 (plain mean). use [S,N]
    float (0 or 1) or None: sources that may take part at each pixel (the others get weight 0, and
    the plain mean runs over these). gap > 0: see _within_gap."""
    is_good = costs < good
    ng = is_good.sum(0)
    nb = (costs > bad).sum(0)
    lik = torch.exp(-costs ** 2 / (2 * beta ** 2)) * is_good
    wt = lik.sum(0) / ng.clamp(min=1)
    wt = torch.where((ng > min(n_good, costs.shape[0] - 1)) & (nb < n_bad), wt, torch.zeros_like(wt))
    if use is not None:
        wt = wt * use
    none = wt.sum(0, keepdim=True) <= 0
    wt = torch.where(none, torch.ones_like(wt) if use is None else use, wt)
    return wt if gap <= 0 else _within_gap(costs, wt, gap, use)


def _within_gap(costs: torch.Tensor, wt: torch.Tensor, gap: float, use: torch.Tensor | None) -> torch.Tensor:
    """wt [S,N] with the sources whose best candidate (costs [C,S,N]) is more than `gap` worse than the
    best (usable) source's best set to 0 (ClassicConf.pm_view_gap). On a grazing surface many pixels
    are seen whole by one source only (in the others the window leaves the frame or a nearer surface
    hides part of it): that source's cost alone has its minimum at the surface, a mean with the
    others' has not, and ACMH keeps them where no source passes its counts (the plain mean) or where
    the bad ones still match something well. Where none of the kept sources has a weight, the kept
    ones get 1 (the best source always counts)."""
    best = costs.min(0).values  # [S,N]
    if use is not None:
        best = torch.where(use > 0, best, torch.full_like(best, 9.0))
    keep = (best <= best.min(0, keepdim=True).values + gap).to(wt.dtype)
    kept = wt * keep
    return torch.where(kept.sum(0, keepdim=True) > 0, kept, keep)


def _perturb_normal(n: torch.Tensor, ray: torch.Tensor, angle: float, gen: torch.Generator) -> torch.Tensor:
    """n [3,N] tilted by a random rotation of up to `angle` radians, kept facing the camera."""
    noise = (torch.rand(n.shape, generator=gen, device="cpu", dtype=n.dtype).to(n.device) * 2 - 1) * math.sin(angle)
    m = F.normalize(n + noise, dim=0)
    return torch.where((m * ray).sum(0, keepdim=True) < 0, m, -m)


def _rand(shape, gen, like):
    return torch.rand(shape, generator=gen, device="cpu", dtype=like.dtype).to(like.device)


def _plane_at(d_q, n_q, ray_q, ray_p):
    """Depth at pixel p (ray_p [3,N]) of the planes through d_q along ray_q with normals n_q."""
    num = d_q * (n_q * ray_q).sum(0)
    den = (n_q * ray_p).sum(0)
    out = num / torch.where(den.abs() < 1e-9, torch.full_like(den, -1e-9), den)
    return torch.where(out > 0, out, torch.zeros_like(out))


def _nearest_low_res(size: tuple[int, int], low: tuple[int, int], f: int,
                     device) -> tuple[torch.Tensor, torch.Tensor]:
    """For a full-res [H,W] grid over one at 1/f [h,w] (low-res pixel i = full-res pixel f*i): the
    row [H] and column [W] index of each full-res pixel's nearest low-res pixel."""
    (H, W), (h, w) = size, low
    cy = torch.div(torch.arange(H, device=device) + f // 2, f, rounding_mode="floor").clamp(max=h - 1)
    cx = torch.div(torch.arange(W, device=device) + f // 2, f, rounding_mode="floor").clamp(max=w - 1)
    return cy, cx


def nearest_full_res(t: torch.Tensor, f: int, size: tuple[int, int]) -> torch.Tensor:
    """A map [h,w] at 1/f to [H,W], each pixel taking its nearest low-res pixel's value (the pixel
    whose plane upsample_planes gives it)."""
    if f == 1:
        return t
    cy, cx = _nearest_low_res(size, t.shape, f, t.device)
    return t[cy[:, None], cx[None, :]]


def upsample_planes(depth: torch.Tensor, normal: torch.Tensor, K: torch.Tensor, f: int,
                    size: tuple[int, int]) -> torch.Tensor:
    """Planes found at 1/f (depth [h,w], normal [3,h,w]; low-res pixel i = full-res pixel f*i) to a
    full-res depth [H,W]: each pixel takes the plane of its nearest low-res pixel, evaluated on its
    own ray (exact on planar surfaces, no staircase). K [3,3] at full resolution."""
    H, W = size
    h, w = depth.shape
    ys = torch.arange(H, device=depth.device)
    xs = torch.arange(W, device=depth.device)
    cy, cx = _nearest_low_res(size, (h, w), f, depth.device)
    q = (cy[:, None] * w + cx[None, :]).reshape(-1)
    Ki = torch.linalg.inv(K)
    pix = lambda x, y: Ki @ torch.stack([x, y, torch.ones_like(x)])  # noqa: E731
    gy, gx = torch.meshgrid(ys.to(depth.dtype), xs.to(depth.dtype), indexing="ij")
    rp = pix(gx.reshape(-1), gy.reshape(-1))
    rq = pix((cx[None, :].expand(H, W) * f).reshape(-1).to(depth.dtype),
             (cy[:, None].expand(H, W) * f).reshape(-1).to(depth.dtype))
    return _plane_at(depth.reshape(-1)[q], normal.reshape(3, -1)[:, q], rq, rp).view(H, W)


@torch.inference_mode()
def refine(gray: torch.Tensor, K: torch.Tensor, E: torch.Tensor, depth: torch.Tensor, normal: torch.Tensor,
           conf, src_depths: list | None = None, valid: torch.Tensor | None = None, seed: int = 0,
           use: torch.Tensor | None = None) -> dict:
    """PatchMatch refinement of one view.

    gray [V,1,h,w] luma (reference first), K [V,3,3], E [V,4,4], depth [h,w] start (0 = none: left
    as is), normal [3,h,w] start normals (camera frame, facing the camera), conf: ClassicConf (pm_*
    fields), src_depths per source [h,w] or None (for the geometric term), valid [h,w] bool pixels
    to refine (default: depth > 0), use [S,h,w] bool or None (all): the sources that may score each
    pixel (ClassicConf.extra_vis). Returns depth [h,w], normal [3,h,w], cost [h,w] (weighted
    photometric cost of the final plane, in [0, 2]).
    """
    V, _, h, w = gray.shape
    src = gray[1:]
    depth, normal = depth.clone(), F.normalize(normal.clone(), dim=0)
    valid = (depth > 0) if valid is None else (valid & (depth > 0))
    gen = torch.Generator().manual_seed(seed)
    offsets = _window(conf.pm_window, conf.pm_stride)
    sigma_s = conf.pm_window * conf.pm_stride / 2
    ys, xs = torch.meshgrid(torch.arange(h, device=depth.device), torch.arange(w, device=depth.device), indexing="ij")
    board = ((ys + xs) % 2).reshape(-1)
    flat_valid = valid.reshape(-1)
    cols = [_Colour(torch.nonzero(flat_valid & (board == c))[:, 0], gray, K, E, offsets,
                    conf.pm_sigma_color, sigma_s, conf.var_floor) for c in (0, 1)]
    use_geo = conf.pm_geo > 0 and src_depths is not None and any(s is not None for s in src_depths)
    D, Nn = depth.reshape(-1), normal.reshape(3, -1)
    S = V - 1
    cost_map = torch.full((h * w,), 2.0, dtype=depth.dtype, device=depth.device)
    per_src = torch.full((S, h * w), 2.0, dtype=depth.dtype, device=depth.device)  # current planes' costs
    Ki = torch.linalg.inv(K[0])

    def per_view(col, d, n):
        """[S,N] photometric (+ geometric) cost of planes (d, n) at the colour's pixels."""
        c = plane_cost(col, src, d, n)
        return c + conf.pm_geo * geo_error(col, d, K, E, src_depths, conf.pm_geo_cap) if use_geo else c

    def weighted(c, wt):
        return (c * wt).sum(0) / wt.sum(0)

    use_of = [None if use is None else use.reshape(S, -1)[:, col.idx].to(depth.dtype) for col in cols]
    for col, u in zip(cols, use_of):  # initial costs, plain mean over the (usable) sources
        per_src[:, col.idx] = per_view(col, D[col.idx], Nn[:, col.idx])
        cost_map[col.idx] = per_src[:, col.idx].mean(0) if u is None else weighted(per_src[:, col.idx], u)
    dmin = float(D[flat_valid].min()) if bool(flat_valid.any()) else 1.0
    dists = torch.arange(1, conf.pm_reach + 1, 2, device=depth.device)
    for it in range(conf.pm_iters):
        dr = conf.pm_depth_range * 0.5 ** it
        ang = math.radians(conf.pm_normal_range) * 0.5 ** it
        for col, u in zip(cols, use_of):
            N = col.idx.numel()
            if N == 0:
                continue
            y, x = col.idx // w, col.idx % w
            d0, n0 = D[col.idx], Nn[:, col.idx]
            cand_d, cand_n, cand_c = [d0], [n0], [per_src[:, col.idx]]
            for dy, dx in _DIRS:
                # the other colour's pixels along this direction (odd distances 1, 3, ..): the one
                # with the lowest current cost proposes its plane, carried to this pixel's ray
                q = (y[None] + dy * dists[:, None]).clamp(0, h - 1) * w + (x[None] + dx * dists[:, None]).clamp(0, w - 1)
                cq = torch.where(flat_valid[q], cost_map[q], torch.full_like(cost_map[q], 9.0))
                best = q.gather(0, cq.argmin(0, keepdim=True))[0]
                rq = Ki @ torch.stack([(best % w).to(D.dtype), (best // w).to(D.dtype), torch.ones_like(d0)])
                dp = _plane_at(D[best], Nn[:, best], rq, col.ray)
                ok = dp > 0
                cand_d.append(torch.where(ok, dp, d0))
                cand_n.append(torch.where(ok[None], Nn[:, best], n0))
                cand_c.append(per_view(col, cand_d[-1], cand_n[-1]))
            allc = torch.stack(cand_c)  # [C,S,N]
            wt = view_weights(allc, conf.pm_good, conf.pm_bad, conf.pm_beta, use=u, gap=conf.pm_view_gap)
            sc = (allc * wt).sum(1) / wt.sum(0)  # [C,N]
            k = sc.argmin(0)
            bd = torch.stack(cand_d).gather(0, k[None])[0]
            bn = torch.stack(cand_n).gather(0, k.view(1, 1, N).expand(1, 3, N))[0]
            bc = allc.gather(0, k.view(1, 1, N).expand(1, S, N))[0]
            bs = sc.gather(0, k[None])[0]
            # refinement: perturbed depth, perturbed normal, both, and a random plane nearby
            dpert = bd * (1 + (_rand((N,), gen, bd) * 2 - 1) * dr)
            npert = _perturb_normal(bn, col.ray, ang, gen)
            drand = (bd * (1 + (_rand((N,), gen, bd) * 2 - 1) * conf.pm_random_range)).clamp(min=1e-3 * dmin)
            nrand = _perturb_normal(bn, col.ray, math.radians(60.0), gen)
            for dc, nc in ((dpert, bn), (bd, npert), (dpert, npert), (drand, nrand))[: conf.pm_perturb]:
                c = per_view(col, dc, nc)
                s = weighted(c, wt)
                take = s < bs
                bd, bn = torch.where(take, dc, bd), torch.where(take[None], nc, bn)
                bc, bs = torch.where(take[None], c, bc), torch.where(take, s, bs)
            D[col.idx], Nn[:, col.idx], cost_map[col.idx], per_src[:, col.idx] = bd, bn, bs, bc
    return {"depth": D.view(h, w), "normal": Nn.view(3, h, w), "cost": cost_map.view(h, w)}
