"""Analytic test scenes for the depth methods: textured planes rendered by exact ray-plane
intersection (3x3 supersampled, so no aliasing), with exact GT depth in every view and an optional
textureless disc. Used by tests/depth (on the tests pythonpath, like helpers.py)."""

from __future__ import annotations

import numpy as np


def look_at(eye, target, up=(0.0, -1.0, 0.0)) -> np.ndarray:
    """World->camera 4x4 for an OpenCV camera at eye looking at target (y down)."""
    eye, target, up = (np.asarray(v, np.float64) for v in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(up, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    E = np.eye(4)
    E[:3, :3] = R
    E[:3, 3] = -R @ eye
    return E


def _texture(uv: np.ndarray, rng_seed: int, freq: float) -> np.ndarray:
    """Sum of random oriented sinusoids (frequencies freq .. 4 freq, amplitude ~ 1/f), values in
    ~[0.1, 0.9]."""
    rng = np.random.default_rng(rng_seed)
    out = np.zeros(uv.shape[0])
    n = 48
    for _ in range(n):
        a = rng.uniform(0, np.pi)
        f = freq * np.exp(rng.uniform(0, np.log(4)))
        ph = rng.uniform(0, 2 * np.pi)
        out += np.sin(f * (uv[:, 0] * np.cos(a) + uv[:, 1] * np.sin(a)) + ph) / f
    out = out / np.abs(out).max()
    return 0.5 + 0.4 * out


def render_planes(planes, K, extrinsics, size, seed=0, freq=15.0, textureless_disc=None, ss=3):
    """Render views of textured planes.

    planes: list of (normal[3], c) with n . X = c in world. K [3,3]; extrinsics list of [4,4];
    size (W, H). textureless_disc: (centre[3], radius) on plane 0 drawn with constant albedo.
    Returns imgs [V,3,H,W] float32 in [0,1], depth [V,H,W] (0 = no hit), flat [V,H,W] bool
    (pixel shows the textureless disc).
    """
    W, H = size
    offs = (np.arange(ss) - (ss - 1) / 2) / ss  # ss x ss supersampling around each pixel: no aliasing
    imgs, depths, flats = [], [], []
    for E in extrinsics:
        acc = 0
        for oy in offs:
            for ox in offs:
                rgb, depth, flat = _render_one(planes, K, E, W, H, ox, oy, seed, freq, textureless_disc)
                acc = acc + rgb / ss ** 2
                if ox == offs[ss // 2] and oy == offs[ss // 2]:
                    d0, f0 = depth, flat
        imgs.append(acc)
        depths.append(d0)
        flats.append(f0)
    return (np.clip(np.stack(imgs), 0, 1).astype(np.float32), np.stack(depths).astype(np.float32),
            np.stack(flats))


def _render_one(planes, K, E, W, H, ox, oy, seed, freq, textureless_disc):
    y, x = np.mgrid[0:H, 0:W].astype(np.float64)
    pix = np.stack([x + ox, y + oy, np.ones_like(x)], -1).reshape(-1, 3)
    rays_c = pix @ np.linalg.inv(K).T  # z = 1
    if True:
        R, t = E[:3, :3], E[:3, 3]
        C = -R.T @ t
        dirs = rays_c @ R  # world directions (z-depth units)
        best = np.full(len(dirs), np.inf)
        col = np.zeros(len(dirs))
        flat = np.zeros(len(dirs), bool)
        for i, (n, c) in enumerate(planes):
            n = np.asarray(n, np.float64)
            n = n / np.linalg.norm(n)
            den = dirs @ n
            with np.errstate(divide="ignore", invalid="ignore"):
                tt = (c - C @ n) / den
            hit = np.isfinite(tt) & (tt > 1e-6) & (tt < best)
            P = C + tt[hit, None] * dirs[hit]
            a = np.cross(n, [0.3, 0.5, 0.8])
            a /= np.linalg.norm(a)
            b = np.cross(n, a)
            uv = np.stack([P @ a, P @ b], -1)
            val = _texture(uv, seed + 17 * i, freq)
            fl = np.zeros(hit.sum(), bool)
            if textureless_disc is not None and i == 0:
                ctr, rad = textureless_disc
                fl = np.linalg.norm(P - np.asarray(ctr), axis=1) < rad
                val = np.where(fl, 0.55, val)
            best[hit] = tt[hit]
            col[hit] = val
            flat[hit] = fl
        depth = np.where(np.isfinite(best), best, 0.0).reshape(H, W)
        shade = col.reshape(H, W)
        rgb = np.stack([shade * 0.95, shade, shade * 0.9], 0)
        return rgb, depth, flat.reshape(H, W)


