"""Synthetic scenes with exact ground truth (`gomvs synth`).

``render_scene(out, kind, views, size, seed)`` writes a scene in the MVSNet layout (DESIGN.md) that
``gomvs import`` and every later stage read as it is::

    out/images/XXXXXXXX.png         8-bit RGB photos
    out/cams/XXXXXXXX_cam.txt       world->camera extrinsic, K at image res, depth line from GT
    out/pair.txt                    10 best sources per view, scored from GT (MVSNet's angle score)
    out/gt/depth/XXXXXXXX.pfm       z-depth, integer-pixel convention, 0 = no surface (+ .png preview)
    out/gt/normals/XXXXXXXX.npy     camera-frame unit normals facing the camera, (n+1)/2 on disk (+ .png)
    out/gt/planar/XXXXXXXX.png      255 where the pixel's 3x3 neighbourhood lies on one flat face
    out/gt/textureless/XXXXXXXX.png 255 on the untextured surface (textureless=True only)
    out/gt/mesh.ply                 the exact GT triangle mesh, world frame
    out/gt/points.ply               dense area-uniform samples of the seen surface: normals, colour, n_views
    out/gt/scene.json               kind, seed, views, size, extent, units, bbox, files

``make_scene`` / ``sample_cameras`` / ``render_views`` give the same data in memory, and
``render_sample`` wraps them into one training sample (cams with depth ranges included).
"""

from __future__ import annotations

import json
import shutil
import tempfile
from pathlib import Path

import numpy as np

from .. import io, log, preview
from ..errors import GomvsError
from .cameras import intrinsics, look_at, sample_cameras  # noqa: F401
from .geometry import KINDS, Scene, make_scene  # noqa: F401
from .look import LOOKS, Look, get_look  # noqa: F401
from .render import albedo, render_views  # noqa: F401

DEPTH_NUM = 192


def _project(points: np.ndarray, cam: io.Camera) -> tuple[np.ndarray, np.ndarray]:
    """geometry.project with einsum: [N,3]x[3,3] through BLAS is slow here (thread start-up and
    oversubscription on a shared machine), and these calls see millions of points."""
    pc = np.einsum("ij,nj->ni", cam.extrinsic[:3, :3], points) + cam.extrinsic[:3, 3]
    z = pc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = np.einsum("ij,nj->ni", cam.K[:2], pc) / z[:, None]
    return uv, z


def _unproject(xs: np.ndarray, ys: np.ndarray, d: np.ndarray, cam: io.Camera) -> np.ndarray:
    """World points [N,3] of integer pixels (xs, ys) at depths d (geometry.backproject, per pixel)."""
    pix = np.stack([xs, ys, np.ones_like(xs)], 1).astype(np.float64)
    pc = np.einsum("ij,nj->ni", np.linalg.inv(cam.K), pix) * d[:, None]
    return np.einsum("ji,nj->ni", cam.extrinsic[:3, :3], pc - cam.extrinsic[:3, 3])


def depth_line(cam: io.Camera, depth: np.ndarray, margin: float = 0.03) -> io.Camera:
    """Fill the cam's depth line from the GT depth range of its view, widened by ``margin``."""
    d = depth[depth > 0]
    if d.size == 0:
        raise GomvsError("a synthetic view sees no surface; try another --seed")
    lo, hi = float(d.min()) * (1 - margin), float(d.max()) * (1 + margin)
    return io.Camera(cam.extrinsic, cam.K, lo, (hi - lo) / DEPTH_NUM, DEPTH_NUM, hi)


def angle_weight(theta_deg: np.ndarray, theta0: float = 5.0, s1: float = 1.0, s2: float = 10.0) -> np.ndarray:
    """MVSNet's view-selection kernel: peaks at a triangulation angle of theta0, falls off fast
    below (too little baseline) and slowly above."""
    s = np.where(theta_deg <= theta0, s1, s2)
    return np.exp(-((theta_deg - theta0) ** 2) / (2 * s * s))


def gt_pairs(cams: list[io.Camera], depth: np.ndarray, n_src: int = 10, samples: int = 3000,
             seed: int = 0) -> io.Pairs:
    """Pairs from GT: for a grid of valid reference pixels, the surface point is back-projected,
    kept where the source view sees it (inside the image, GT depth agrees within 1 %), and scored
    by the angle kernel of the two viewing rays. Score = mean kernel x visible fraction x 100, so
    it reads like the fraction of the reference surface a source sees well."""
    V, H, W = depth.shape
    rng = np.random.default_rng(seed)
    pairs: io.Pairs = {}
    for r in range(V):
        ys, xs = np.nonzero(depth[r] > 0)
        if len(ys) > samples:
            pick = rng.choice(len(ys), samples, replace=False)
            ys, xs = ys[pick], xs[pick]
        pts = _unproject(xs, ys, depth[r][ys, xs], cams[r])
        scores = []
        for s in range(V):
            if s == r or len(pts) == 0:
                continue
            uv, z = _project(pts, cams[s])
            u, v = np.round(uv[:, 0]).astype(np.int64), np.round(uv[:, 1]).astype(np.int64)
            inside = (z > 0) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
            vis = np.zeros(len(pts), bool)
            ds = depth[s][v[inside], u[inside]]
            vis[inside] = (ds > 0) & (np.abs(ds - z[inside]) < 0.01 * z[inside])
            if not vis.any():
                continue
            a = pts[vis] - cams[r].center
            b = pts[vis] - cams[s].center
            cos = np.einsum("ij,ij->i", a, b) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
            theta = np.degrees(np.arccos(np.clip(cos, -1, 1)))
            scores.append((s, float(angle_weight(theta).sum() / len(pts) * 100)))
        scores.sort(key=lambda x: -x[1])
        pairs[r] = [(s, sc) for s, sc in scores[:n_src] if sc > 0]
    return pairs


def render_sample(kind: str | None = None, seed: int = 0, views: int = 5, size=(160, 128),
                  textureless: bool = False, pairs: bool = False, **render_kw) -> dict:
    """One training sample in memory: a fresh scene (``kind`` None picks one from the seed), its
    cameras with GT depth lines filled (``cams``: list of io.Camera), and ``render_views`` output
    (images [V,H,W,3] uint8, depth [V,H,W], normals [V,3,H,W], masks). ``pairs=True`` adds the
    GT view selection (io.Pairs). View 0 is a natural reference: the others are its ring/walk
    neighbours."""
    if kind is None:
        kind = KINDS[int(np.random.default_rng([int(seed), 101]).integers(len(KINDS)))]
    w, h = _check_args(kind, views, size)
    scene = make_scene(kind, seed, textureless)
    cams = sample_cameras(scene, views, (w, h), seed)
    out = render_views(scene, cams, (w, h), seed=seed, **render_kw)
    out["cams"] = [depth_line(c, d) for c, d in zip(cams, out["depth"])]
    out["kind"], out["scene"] = kind, scene
    if pairs:
        out["pairs"] = gt_pairs(out["cams"], out["depth"], seed=seed)
    return out


def _sample_points(scene: Scene, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """n area-uniform points on the GT mesh: xyz [n,3] and their triangle ids [n]."""
    rng = np.random.default_rng(seed)
    tri = rng.choice(len(scene.triangles), n, p=scene.tri_area / scene.tri_area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    sq = np.sqrt(r1)
    bary = np.stack([1 - sq, sq * (1 - r2), sq * r2], 1)
    return np.einsum("nk,nkj->nj", bary, scene.vertices[scene.triangles[tri]]), tri


def sample_surface(scene: Scene, n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """n area-uniform points on the GT mesh: xyz [n,3], outward normals [n,3], albedo rgb uint8 [n,3]."""
    xyz, tri = _sample_points(scene, n, seed)
    rgb = albedo(scene, xyz, scene.tri_part[tri]) ** (1 / 2.2) * 255
    return xyz, scene.tri_normals[tri], rgb.astype(np.uint8)


def seen_surface(scene: Scene, cams: list[io.Camera], size, n: int, seed: int = 0):
    """n area-uniform samples of the surface that at least one view sees (hidden faces such as the
    underside of the table are left out, like a scanned benchmark GT): xyz [n,3], outward normals
    [n,3], albedo rgb uint8 [n,3] (sRGB), n_views [n] (how many views see each)."""
    chunks, have, frac = [], 0, 0.5
    for r in range(6):  # draw until n are seen; each round sized by the seen fraction so far
        m = int(min(max((n - have) / max(frac, 1e-3) * 1.2, 1000), 20 * n + 1000))
        xyz, tri = _sample_points(scene, m, seed * 8 + r)
        seen = count_views(scene, cams, size, xyz)
        frac = max((seen > 0).mean(), 1e-3)
        keep = np.flatnonzero(seen > 0)[: n - have]
        chunks.append((xyz[keep], tri[keep], seen[keep]))
        have += len(keep)
        if have >= n:
            break
    xyz, tri, seen = (np.concatenate(c) for c in zip(*chunks))
    rgb = (albedo(scene, xyz, scene.tri_part[tri]) ** (1 / 2.2) * 255).astype(np.uint8)
    return xyz, scene.tri_normals[tri], rgb, seen


def count_views(scene: Scene, cams: list[io.Camera], size, xyz: np.ndarray) -> np.ndarray:
    """How many views see each surface point [N,3]: inside the image and nothing in front of it
    (a ray cast from the camera centre first hits the mesh at the point itself). [N] int32."""
    import open3d as o3d

    w, h = size
    tol = 1e-3 * scene.extent
    count = np.zeros(len(xyz), np.int32)
    for cam in cams:
        uv, z = _project(xyz, cam)
        inside = np.flatnonzero((z > 0) & (uv[:, 0] > -0.5) & (uv[:, 0] < w - 0.5)
                                & (uv[:, 1] > -0.5) & (uv[:, 1] < h - 0.5))
        d = xyz[inside] - cam.center  # t = 1 at the point
        rays = np.concatenate([np.broadcast_to(cam.center, d.shape), d], 1).astype(np.float32)
        t = scene.raycaster().cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        count[inside[t > 1 - tol / np.linalg.norm(d, axis=1)]] += 1
    return count


def write_mesh(path: Path, vertices: np.ndarray, triangles: np.ndarray) -> None:
    """Binary PLY triangle mesh, float32 vertices (readable by io.read_ply and Open3D)."""
    from plyfile import PlyData, PlyElement

    vert = np.empty(len(vertices), [("x", "<f4"), ("y", "<f4"), ("z", "<f4")])
    vert["x"], vert["y"], vert["z"] = vertices.T
    face = np.empty(len(triangles), [("vertex_indices", "i4", (3,))])
    face["vertex_indices"] = triangles
    data = PlyData([PlyElement.describe(vert, "vertex"), PlyElement.describe(face, "face")], byte_order="<")
    io.atomic_save(Path(path), lambda p: data.write(str(p)))


def _check_args(kind: str, views: int, size) -> tuple[int, int]:
    if kind not in KINDS:
        raise GomvsError(f"unknown scene kind '{kind}'; choose one of {', '.join(KINDS)}")
    if int(views) < 2:
        raise GomvsError(f"--views {views}: a multi-view scene needs at least 2 views")
    try:
        w, h = (int(v) for v in size)
    except (TypeError, ValueError):
        raise GomvsError(f"--size {size}: expected two integers W H") from None
    if w < 16 or h < 16 or w > 8192 or h > 8192:
        raise GomvsError(f"--size {w} {h}: width and height must be between 16 and 8192 pixels")
    return w, h


def render_scene(out: Path, kind: str = "object", views: int = 16, size=(640, 480), seed: int = 0,
                 textureless: bool = False, points: int = 200_000, shadows: bool = True,
                 noise_sigma: float = 0.0, path: str = "orbit", look: "Look | str | None" = None) -> Path:
    """Render a synthetic scene with exact GT into ``out`` (layout in the module docstring).
    ``path``: the camera path, "orbit" (around / along the scene) or "forward" (a hand-held video
    walking towards it; :func:`pipelines.synth.cameras.forward_path`).

    Writes into a temporary sibling folder and swaps it in at the end, so an interrupted run never
    leaves half a scene. An existing ``out`` is replaced only if it is empty or a previous synth
    scene (has gt/scene.json). Returns ``out``.
    """
    timer = log.Timer()
    w, h = _check_args(kind, views, size)
    out = Path(out)
    if out.exists() and (not out.is_dir()
                         or (any(out.iterdir()) and not (out / "gt" / "scene.json").exists())):
        raise GomvsError(f"{out}: exists and is not an empty folder or a synth scene; choose a new folder")
    scene = make_scene(kind, seed, textureless)
    scene.look = get_look(look)  # albedo and per-view exposure (synth.look); the default changes nothing
    cams = sample_cameras(scene, int(views), (w, h), seed, path)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.synth-"))
    tmp.chmod(io.default_mode(directory=True))  # mkdtemp makes 0700; the scene folder is renamed from it
    try:
        _write(tmp, scene, cams, (w, h), seed, points, shadows, noise_sigma)
        if out.exists():
            old = out.with_name(f".{out.name}.old-{tmp.name[-8:]}")
            out.rename(old)
            tmp.rename(out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    log.summary("synth", f"{kind} scene, {views} views {w}x{h}, seed {seed}", timer.elapsed, str(out))
    return out


def _write(root: Path, scene: Scene, cams: list[io.Camera], size, seed, n_points, shadows,
           noise_sigma) -> None:
    w, h = size
    V = len(cams)
    for sub in ("images", "cams", "gt/depth", "gt/normals", "gt/planar"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    if scene.textureless:
        (root / "gt/textureless").mkdir(parents=True)
    from .render import planar_mask, render_view

    rng = np.random.default_rng([int(seed), 31])
    depth = np.zeros((V, h, w), np.float32)
    planar_flags, textureless_flags = scene.planar_parts(), scene.textureless_parts()
    for i in log.track(range(V), "rendering views"):
        o = render_view(scene, cams[i], (w, h), shadows, noise_sigma, rng, scene.look.view_gain(seed, i),
                        np.random.default_rng([int(seed), 59, i]))  # the look's sensor noise: own stream
        name = io.view_name(i)
        depth[i] = o["depth"]
        cams[i] = depth_line(cams[i], o["depth"])
        io.write_image(root / "images" / f"{name}.png", o["image"])
        io.write_cam(root / "cams" / f"{name}_cam.txt", cams[i])
        io.write_pfm(root / "gt/depth" / f"{name}.pfm", o["depth"])
        io.write_normal(root / "gt/normals" / f"{name}.npy", o["normal"])
        preview.depth_png(root / "gt/depth" / f"{name}.png", o["depth"])
        preview.normal_png(root / "gt/normals" / f"{name}.png", o["normal"])
        hitp = o["part"] >= 0
        part = np.maximum(o["part"], 0)
        planar = planar_mask(o["plane"], planar_flags[part] & hitp)
        io.write_image(root / "gt/planar" / f"{name}.png", planar.astype(np.uint8) * 255)
        if scene.textureless:
            io.write_image(root / "gt/textureless" / f"{name}.png",
                           (textureless_flags[part] & hitp).astype(np.uint8) * 255)
    io.write_pair(root / "pair.txt", gt_pairs(cams, depth, seed=seed))
    write_mesh(root / "gt/mesh.ply", scene.vertices, scene.triangles)
    xyz, nrm, rgb, seen = seen_surface(scene, cams, size, int(n_points), seed)
    io.write_ply(root / "gt/points.ply", xyz, rgb, nrm, extra={"n_views": seen})
    meta = {
        "kind": scene.kind, "seed": int(seed), "views": V, "size": [w, h],
        "extent": scene.extent, "units": "scene units (object ~7 across; a storey ~3)",
        "bbox": scene.bbox.tolist(), "textureless": bool(scene.textureless), "look": scene.look.as_dict(),
        "light_dir": scene.light_dir.tolist(), "ambient": scene.ambient,
        "depth_convention": "z-depth, integer pixels: pixel (x,y) back-projects through K^-1 [x,y,1]",
        "parts": [{"name": p.name, "flat": p.flat, "textureless": p.material.textureless}
                  for p in scene.parts],
        "points_note": "gt/points.ply holds only surface seen by >= 1 view; property n_views counts them",
        "files": {"depth": "gt/depth", "normals": "gt/normals", "planar": "gt/planar",
                  "textureless": "gt/textureless" if scene.textureless else None,
                  "mesh": "gt/mesh.ply", "points": "gt/points.ply"},
    }
    io.atomic_write_bytes(root / "gt/scene.json", json.dumps(meta, indent=1).encode())
