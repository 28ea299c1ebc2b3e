"""Rendering of synthetic scenes: procedural 3-D texture, Lambert shading, exact GT depth and normals.

Everything here is view-independent except visibility: the texture is a function of the 3-D hit
point and the shading is Lambertian with a fixed directional light (and cast shadows), so the same
surface point has the same colour in every view -- the photo-consistency assumption MVS relies on.

Pixel convention: pixel (x, y) is the ray through K^-1 [x, y, 1] (integer pixels, DESIGN.md).
Open3D's ``create_rays_pinhole`` shoots through pixel centres (u + 0.5, v + 0.5), so we pass it K
with cx + 0.5, cy + 0.5 (shared/reference/packages.md) and its ``t_hit`` is then our z-depth.
"""

from __future__ import annotations

import numpy as np

from ..io import Camera
from .look import camera_encoded, camera_linear, restyle

_MASK32 = np.uint32(0xFFFFFFFF)


# ----------------------------------------------------------------------------------------- noise
def _mix32(h: np.ndarray) -> np.ndarray:
    """Integer finaliser (murmur3 fmix32): uint32 -> well-scrambled uint32."""
    h = h ^ (h >> np.uint32(16))
    h = h * np.uint32(0x85EBCA6B)
    h = h ^ (h >> np.uint32(13))
    h = h * np.uint32(0xC2B2AE35)
    return h ^ (h >> np.uint32(16))


def value_noise(p: np.ndarray, seed: int) -> np.ndarray:
    """Smooth 3-D value noise in [0, 1] at points p [N, 3] (float32). Not periodic: lattice values
    come from an integer hash, so the texture never repeats within a scene (a repeating texture
    broke SfM registration, packages.md)."""
    f = np.floor(p)
    t = p - f
    t = t * t * t * (t * (t * 6.0 - 15.0) + 10.0)  # quintic fade: C2-continuous, no grid creases
    i = f.astype(np.int64).astype(np.uint32)  # wraps negatives; fine for a hash
    s = np.uint32((seed * 0x9E3779B1) & 0xFFFFFFFF)
    hx = (i[:, 0] * np.uint32(0x8DA6B343), (i[:, 0] + np.uint32(1)) * np.uint32(0x8DA6B343))
    hy = (i[:, 1] * np.uint32(0xD8163841), (i[:, 1] + np.uint32(1)) * np.uint32(0xD8163841))
    hz = (i[:, 2] * np.uint32(0xCB1AB31F) ^ s, (i[:, 2] + np.uint32(1)) * np.uint32(0xCB1AB31F) ^ s)
    inv = np.float32(1.0 / 4294967296.0)
    c = [[[_mix32(hx[a] ^ hy[b] ^ hz[cz]).astype(np.float32) * inv for cz in (0, 1)] for b in (0, 1)]
         for a in (0, 1)]
    tx, ty, tz = t[:, 0], t[:, 1], t[:, 2]
    x00 = c[0][0][0] + (c[1][0][0] - c[0][0][0]) * tx
    x10 = c[0][1][0] + (c[1][1][0] - c[0][1][0]) * tx
    x01 = c[0][0][1] + (c[1][0][1] - c[0][0][1]) * tx
    x11 = c[0][1][1] + (c[1][1][1] - c[0][1][1]) * tx
    y0 = x00 + (x10 - x00) * ty
    y1 = x01 + (x11 - x01) * ty
    return y0 + (y1 - y0) * tz


def _frame(seed: int, octaves: int) -> tuple[np.ndarray, np.ndarray]:
    """A random rotation (one per noise channel: lattice axes must not line up with the scene's
    axis-aligned planes, where value noise would show the grid) and a random offset per octave."""
    rng = np.random.default_rng(seed)
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    return ((q * np.sign(np.diag(r))).astype(np.float32),
            rng.uniform(-1000, 1000, (octaves, 3)).astype(np.float32))


def fbm(p: np.ndarray, freq: float, octaves: int, seed: int, footprint: np.ndarray | None = None,
        gain: float = 0.6) -> np.ndarray:
    """Multi-octave noise in ~[0, 1] at p [N, 3]. ``footprint`` [N] (world size of one pixel at the
    point) fades out octaves finer than ~1.5-3 pixels: each view then sees the same band-limited
    texture instead of view-dependent aliasing, which keeps matching costs honest."""
    rot, offs = _frame(seed, octaves)
    q = np.einsum("ij,kj->ik", p, rot)  # einsum: ~3x faster than float32 matmul for [N,3]x[3,3]
    total = np.zeros(len(p), np.float32)
    inv_fp = None if footprint is None else np.float32(1.0) / np.maximum(footprint, np.float32(1e-9))
    norm, amp, fr = 0.0, 1.0, freq
    for o in range(octaves):
        norm += amp * amp
        if inv_fp is None:
            total += amp * (value_noise(q * np.float32(fr) + offs[o], seed * 131 + o) - 0.5)
        else:
            # lattice spacing in pixels -> weight 0 below 1.5 px (past Nyquist), 1 above 3 px
            w = np.clip((inv_fp * np.float32(1.0 / fr) - 1.5) * np.float32(1 / 1.5), 0.0, 1.0)
            idx = np.flatnonzero(w)
            if len(idx) == len(p):
                total += amp * w * (value_noise(q * np.float32(fr) + offs[o], seed * 131 + o) - 0.5)
            elif len(idx):  # fine octaves only matter for the nearby points: evaluate just those
                total[idx] += amp * w[idx] * (value_noise(q[idx] * np.float32(fr) + offs[o],
                                                          seed * 131 + o) - 0.5)
        amp *= gain
        fr *= 2.0
    # octaves are independent: dividing by the root of the summed squared amplitudes keeps the
    # contrast (std ~0.24; one value-noise octave has std ~0.2) whatever the number of octaves
    return 0.5 + total * np.float32(1.2 / np.sqrt(norm))


def albedo(scene, points: np.ndarray, part: np.ndarray, footprint: np.ndarray | None = None) -> np.ndarray:
    """Surface colour (linear RGB in [0, 1]) [N, 3] at world points [N, 3] on parts [N]."""
    out = np.zeros((len(points), 3), np.float32)
    p = points.astype(np.float32)
    for pid in np.unique(part):
        m = part == pid
        mat = scene.parts[pid].material
        if mat.textureless:
            out[m] = mat.colors[0]
            continue
        pm, fp = p[m], (None if footprint is None else footprint[m])
        s = mat.seed
        f = 1.0 / mat.scale  # mat.scale: size of the largest colour blobs in scene units
        region = fbm(pm, f, 2, s, fp)  # large colour regions
        # fine detail down to ~1/200 of the region size (octaves below 2 px are faded per view): a
        # flat spectrum (gain 0.8) so matching windows find texture at every image scale
        detail = fbm(pm, f * 3.0, 7, s + 1, fp, gain=0.8)
        spots = fbm(pm, f * 6.0, 2, s + 2, fp)
        t = np.clip(region, 0, 1)[:, None]
        col = mat.colors[0] * (1 - t) + mat.colors[1] * t
        edge = np.clip((spots - 0.62) * 12.0, 0, 1)[:, None]  # blotches of a third colour
        col = col * (1 - edge) + mat.colors[2] * edge
        # small dark speckles with crisp edges: blob-like corners that double SIFT's keypoints
        speck = fbm(pm, f * 16.0, 2, s + 3, fp)
        col = col * (1 - 0.7 * np.clip((speck - 0.68) * 12.0, 0, 1))[:, None]
        lum = np.clip(0.2 + 1.6 * detail, 0.12, 1.7)[:, None]
        out[m] = np.clip(col * lum, 0, 1)
        look = getattr(scene, "look", None)
        if look is not None and not look.plain:
            out[m] = restyle(look, out[m], pm, mat, scene.parts[pid].flat, int(pid), s, detail)
    return out


# ----------------------------------------------------------------------------------------- casting
def _rays(scene, cam: Camera, w: int, h: int):
    import open3d as o3d

    K = np.asarray(cam.K, np.float64).copy()
    K[0, 2] += 0.5  # Open3D shoots through (u + 0.5, v + 0.5); shift so pixel (x, y) is K^-1 [x, y, 1]
    K[1, 2] += 0.5
    return o3d.t.geometry.RaycastingScene.create_rays_pinhole(
        o3d.core.Tensor(K), o3d.core.Tensor(np.asarray(cam.extrinsic, np.float64)), w, h)


def render_view(scene, cam: Camera, size: tuple[int, int], shadows: bool = True, noise_sigma: float = 0.0,
                rng: np.random.Generator | None = None, gain: np.ndarray | None = None,
                camera_rng: np.random.Generator | None = None) -> dict[str, np.ndarray]:
    """One view: image [H,W,3] uint8, depth [H,W] f32 (0 = miss), normal [3,H,W] f32 (camera frame,
    facing the camera; 0 = miss), part [H,W] int32 (-1 = miss), plane [H,W] int32 (-1 = not flat).
    ``gain`` [3]: this view's exposure x white balance on linear RGB (synth.look), None = 1.
    ``camera_rng``: the view's own stream for the look's sensor noise (the ``noise_sigma`` draws from
    ``rng`` stay as they were). GT depth and normals are the exact surface's whatever the look."""
    import open3d as o3d

    w, h = size
    rc = scene.raycaster()
    rays = _rays(scene, cam, w, h)
    hit = rc.cast_rays(rays)
    t = hit["t_hit"].numpy().reshape(-1)
    idx = np.flatnonzero(np.isfinite(t))  # hit pixels, flat index
    tri = hit["primitive_ids"].numpy().reshape(-1)[idx].astype(np.int64)
    depth = np.zeros(h * w, np.float32)
    depth[idx] = t[idx]

    dirs = rays.numpy().reshape(-1, 6)[:, 3:]  # world ray directions (camera z = 1), float32
    d_hit = dirs[idx].astype(np.float64)
    n_world = scene.tri_normals[tri]  # exact face normals of the GT mesh (float64)
    dn = np.einsum("ij,ij->i", n_world, d_hit)
    n_world = n_world * np.where(dn > 0, -1.0, 1.0)[:, None]  # orient towards the viewer
    normal = np.zeros((3, h * w), np.float32)
    normal[:, idx] = np.einsum("ij,nj->in", np.asarray(cam.extrinsic[:3, :3], np.float64), n_world)

    part = np.full(h * w, -1, np.int32)
    part[idx] = scene.tri_part[tri]
    plane = np.full(h * w, -1, np.int32)
    plane[idx] = scene.tri_plane[tri]

    # world hit points in float64 from the camera centre and the integer-pixel ray
    pts = cam.center[None] + d_hit * depth[idx][:, None]
    # world size of a pixel at the point; slanted surfaces stretch it by 1/cos (capped)
    cosang = np.abs(dn) / np.linalg.norm(d_hit, axis=1)
    footprint = (depth[idx] / float(cam.K[0, 0]) / np.maximum(cosang, 0.25)).astype(np.float32)
    col = albedo(scene, pts, part[idx], footprint)

    ndotl = np.clip(n_world @ scene.light_dir, 0, None)
    if shadows and len(idx):
        # shadow rays from just off the surface towards the (directional) light
        sr = np.empty((len(idx), 6), np.float32)
        sr[:, :3] = pts + n_world * (1e-4 * scene.extent)
        sr[:, 3:] = scene.light_dir
        occluded = np.isfinite(rc.cast_rays(o3d.core.Tensor(sr))["t_hit"].numpy())
        occluded &= ~scene.textureless_parts()[part[idx]]  # untextured surfaces stay one flat colour
        ndotl[occluded] = 0.0
    shade = (scene.ambient + (1 - scene.ambient) * ndotl).astype(np.float32)

    img = np.empty((h * w, 3), np.float32)
    img[idx] = col * shade[:, None] * scene.light_color.astype(np.float32)
    look = getattr(scene, "look", None)
    if look is not None and look.specular > 0 and len(idx):
        # Blinn-Phong: the half vector between light and eye moves with the camera, so the highlight
        # is not where the other views see it (ndotl is 0 in shadow: no highlight there)
        v = -d_hit / np.linalg.norm(d_hit, axis=1, keepdims=True)
        half = v + scene.light_dir[None]
        half /= np.maximum(np.linalg.norm(half, axis=1, keepdims=True), 1e-12)
        spec = look.specular * np.clip(np.einsum("ij,ij->i", n_world, half), 0, None) ** look.shininess
        img[idx] += ((spec * (ndotl > 0))[:, None] * scene.light_color).astype(np.float32)
    # background: a smooth sky gradient by ray direction (at infinity, so consistent across views)
    miss = np.flatnonzero(~np.isfinite(t))
    if len(miss):
        dm = dirs[miss]
        up = np.clip((dm @ scene.up.astype(np.float32)) / np.linalg.norm(dm, axis=1) * 0.5 + 0.5, 0,
                     1)[:, None]
        img[miss] = scene.sky[0] * (1 - up) + scene.sky[1] * up
    if gain is not None:
        img *= gain
    camera = look is not None and (look.blur > 0 or look.vignette > 0 or look.sensor_noise > 0)
    if camera:
        img = camera_linear(look, img.reshape(h, w, 3), np.asarray(cam.K, np.float64),
                            camera_rng or np.random.default_rng(0)).reshape(-1, 3)
    out = _SRGB_LUT[(np.clip(img, 0, 1) * (len(_SRGB_LUT) - 1)).astype(np.int32)]
    if noise_sigma > 0:
        out = out + (rng or np.random.default_rng()).normal(0, noise_sigma, out.shape)
    image = np.clip(np.round(out), 0, 255).astype(np.uint8).reshape(h, w, 3)
    if look is not None and look.jpeg:
        image = camera_encoded(look, image)
    return {"image": image, "depth": depth.reshape(h, w), "normal": normal.reshape(3, h, w),
            "part": part.reshape(h, w), "plane": plane.reshape(h, w)}


# linear -> sRGB-ish (gamma 2.2) x 255, as a table: pow() over every pixel is slow
_SRGB_LUT = (np.linspace(0, 1, 4096) ** (1 / 2.2) * 255).astype(np.float32)


def render_views(scene, cams: list[Camera], size: tuple[int, int], shadows: bool = True,
                 noise_sigma: float = 0.0, seed: int = 0) -> dict[str, np.ndarray]:
    """Render views in memory (for training data on the fly), with the scene's look (``scene.look``),
    its per-view exposure (``Look.view_gain``) included: before 61ae6ca only render_scene applied the
    exposure, so in memory a scene with the exposure or hard look now gets other pixels than it did
    (no caller passes a looked scene today).

    Returns images [V,H,W,3] uint8, depth [V,H,W] float32 (z-depth, 0 = miss), normals [V,3,H,W]
    float32 (camera frame, facing the camera, 0 = miss), part [V,H,W] int32 (part id, -1 = miss),
    planar [V,H,W] bool (interior of flat large surfaces), textureless [V,H,W] bool.
    """
    w, h = int(size[0]), int(size[1])
    rng = np.random.default_rng(seed)
    look = getattr(scene, "look", None)
    outs = [render_view(scene, c, (w, h), shadows, noise_sigma, rng,
                        None if look is None else look.view_gain(seed, i),
                        np.random.default_rng([int(seed), 59, i]))
            for i, c in enumerate(cams)]
    part = np.stack([o["part"] for o in outs])
    return {
        "images": np.stack([o["image"] for o in outs]),
        "depth": np.stack([o["depth"] for o in outs]),
        "normals": np.stack([o["normal"] for o in outs]),
        "part": part,
        "planar": np.stack([planar_mask(o["plane"],
                                        scene.planar_parts()[np.maximum(o["part"], 0)] & (o["part"] >= 0))
                            for o in outs]),
        "textureless": scene.textureless_parts()[np.maximum(part, 0)] & (part >= 0),
    }


def planar_mask(plane: np.ndarray, allowed: np.ndarray) -> np.ndarray:
    """Pixels [H,W] whose whole 3x3 neighbourhood lies on the same plane (so finite differences of
    depth there see one plane), restricted to ``allowed`` (ground, facades, walls, table...)."""
    h, w = plane.shape
    ok = (plane >= 0) & allowed
    pad = np.pad(plane, 1, constant_values=-2)
    for dy in (0, 1, 2):
        for dx in (0, 1, 2):
            ok &= pad[dy:dy + h, dx:dx + w] == plane
    return ok
