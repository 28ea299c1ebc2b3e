"""Fusion benchmark: gomvs fuse (dynamic) vs the release's dynamic_fusion.py vs pycolmap stereo_fusion.

The scene is analytic (a bounded ground plane and two spheres, ray-cast exactly), so ground truth
is exact: GT depth maps are perturbed with 1 % relative noise and 5 % outliers, and each cloud is
scored by accuracy (mean distance to the true surface), completeness (GT points with a cloud
point within 2x the noise) and outliers kept. Timings: `gomvs fuse` as the real stage on a
workspace, in a fresh process (its peak RSS is reported), at 25 / 50 / 100 views.

    python benchmarks/bench_fusion.py                 # 25/50/100 views at 640x480, 10 sources
    python benchmarks/bench_fusion.py --views 25 50 --size 320 240 --skip-colmap

``release_dynamic_fusion`` is a faithful re-statement of the release's per-pair numpy / cv2.remap
algorithm (reading each source depth map from disk per pair, as the script does); it is only the
reference the speed ratio is measured against.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from pipelines.io import Camera, read_pfm, view_name, write_cam, write_image, write_pair, write_pfm  # noqa: E402

# ------------------------------------------------------------------------------------ analytic scene
PLANE_HALF = 4.0
SPHERES = ((np.array([0.0, 0.0, 0.8]), 0.8), (np.array([1.6, 0.7, 0.5]), 0.5))


def look_at(center: np.ndarray, target: np.ndarray) -> np.ndarray:
    """World->camera 4x4 (OpenCV frame) for a camera at ``center`` looking at ``target``, z up."""
    f = target - center
    f = f / np.linalg.norm(f)
    r = np.cross(f, [0.0, 0.0, 1.0])
    r /= np.linalg.norm(r)
    d = np.cross(f, r)
    E = np.eye(4)
    E[:3, :3] = np.stack([r, d, f])
    E[:3, 3] = -E[:3, :3] @ center
    return E


def helix_cameras(n: int, size=(640, 480), radius: float = 5.0, turns: float | None = None) -> list[Camera]:
    """n cameras on a helix around the scene (one turn per 25 views), looking at the big sphere."""
    w, h = size
    K = np.array([[0.8 * w, 0, (w - 1) / 2], [0, 0.8 * w, (h - 1) / 2], [0, 0, 1.0]])
    turns = n / 25 if turns is None else turns
    cams = []
    for i in range(n):
        a = 2 * np.pi * turns * i / n
        z = 1.5 + 2.0 * (i / max(n - 1, 1))
        E = look_at(np.array([radius * np.cos(a), radius * np.sin(a), z]), np.array([0.3, 0.2, 0.4]))
        cams.append(Camera(E, K.copy(), 1.0, 0.05, 192, 12.0))
    return cams


def ray_cast(cam: Camera, hw) -> tuple[np.ndarray, np.ndarray]:
    """Exact z-depth [H,W] (0 = background) and world hit points [H,W,3] of the analytic scene."""
    h, w = hw
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    rays = np.stack([x, y, np.ones_like(x)], -1) @ np.linalg.inv(cam.K).T  # z_cam = 1
    R, C = cam.R, cam.center
    dw = rays @ R  # world direction per unit z-depth
    best = np.full((h, w), np.inf)
    tz = np.where(dw[..., 2] < -1e-9, -C[2] / np.where(dw[..., 2] < -1e-9, dw[..., 2], -1), np.inf)
    hit = C + tz[..., None] * dw
    best = np.where((np.abs(hit[..., 0]) < PLANE_HALF) & (np.abs(hit[..., 1]) < PLANE_HALF), tz, best)
    for c, r in SPHERES:
        oc = C - c
        a = (dw * dw).sum(-1)
        b = 2 * (dw @ oc)
        disc = b * b - 4 * a * ((oc @ oc) - r * r)
        t = np.where(disc > 0, (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a), np.inf)
        best = np.minimum(best, np.where(t > 0, t, np.inf))
    depth = np.where(np.isfinite(best), best, 0.0)
    return depth.astype(np.float32), C + depth[..., None] * dw


def texture(p: np.ndarray) -> np.ndarray:
    """Procedural colour of world points [...,3] -> uint8 [...,3]."""
    v = (0.5 + 0.25 * np.sin(7 * p[..., 0]) * np.cos(5 * p[..., 1])
         + 0.25 * np.sin(11 * p[..., 2] + 3 * p[..., 0]))
    checker = ((np.floor(p[..., 0] * 2) + np.floor(p[..., 1] * 2)) % 2) * 0.2
    rgb = np.stack([v, 0.6 * v + checker, 1 - 0.7 * v], -1)
    return (np.clip(rgb, 0, 1) * 255).astype(np.uint8)


def surface_distance(p: np.ndarray) -> np.ndarray:
    """Distance of points [N,3] to the analytic surface (plane square and spheres)."""
    d = np.abs(p[:, 2])
    for c, r in SPHERES:
        d = np.minimum(d, np.abs(np.linalg.norm(p - c, axis=1) - r))
    return d


def view_pairs(cams: list[Camera], n_src: int) -> dict[int, list[int]]:
    """n_src sources per view: smallest angle between viewing rays to the scene centre, > 3 degrees."""
    target = np.array([0.3, 0.2, 0.4])
    dirs = np.stack([(c.center - target) / np.linalg.norm(c.center - target) for c in cams])
    cos = np.clip(dirs @ dirs.T, -1, 1)
    ang = np.degrees(np.arccos(cos))
    ang[ang < 3] = 1e9
    np.fill_diagonal(ang, 1e9)
    return {i: [int(j) for j in np.argsort(ang[i])[:n_src]] for i in range(len(cams))}


def perturb(depth: np.ndarray, rng: np.random.Generator, noise: float = 0.01, outliers: float = 0.05):
    """GT depth -> (noisy depth, confidence, outlier mask): relative Gaussian noise, and a fraction of
    valid pixels moved 10-40 % along the ray (with the same confidence distribution, so only the
    geometric filter can find them)."""
    valid = depth > 0
    noisy = depth * (1 + noise * rng.standard_normal(depth.shape)).astype(np.float32)
    out = valid & (rng.random(depth.shape) < outliers)
    sign = np.where(rng.random(depth.shape) < 0.5, -1.0, 1.0)
    noisy = np.where(out, depth * (1 + sign * rng.uniform(0.1, 0.4, depth.shape)), noisy)
    conf = np.where(valid, rng.uniform(0.5, 1.0, depth.shape), 0.0)
    return np.where(valid, noisy, 0).astype(np.float32), conf.astype(np.float32), out


def make_scene(n_views: int, size=(640, 480), n_src: int = 10, seed: int = 0, noise: float = 0.01,
               outliers: float = 0.05) -> dict:
    """In-memory scene: cams, GT and noisy depth, confidences, images, pairs, outlier masks."""
    rng = np.random.default_rng(seed)
    cams = helix_cameras(n_views, size)
    hw = (size[1], size[0])
    sc = dict(cams=cams, gt=[], depths=[], confs=[], images=[], outliers=[], pairs=view_pairs(cams, n_src))
    for cam in cams:
        gt, pts = ray_cast(cam, hw)
        d, c, o = perturb(gt, rng, noise, outliers)
        img = texture(pts)
        img[gt == 0] = 40
        for k, v in (("gt", gt), ("depths", d), ("confs", c), ("images", img), ("outliers", o)):
            sc[k].append(v)
    return sc


def gt_points(sc: dict, step: int = 4, every: int = 5) -> np.ndarray:
    """GT surface samples: back-projected GT depth of every ``every``-th view, every ``step``-th pixel."""
    from pipelines.geometry import backproject

    pts = []
    for i in range(0, len(sc["cams"]), every):
        g = sc["gt"][i][::step, ::step]
        cam = sc["cams"][i].scaled(1 / step)  # pixel x' of g is pixel step * x' of the full map
        p = backproject(g, cam.K, cam.extrinsic)[g > 0]
        pts.append(p)
    return np.concatenate(pts)


def score(xyz: np.ndarray, gt_pts: np.ndarray, sigma: float, sample: int = 2_000_000) -> dict:
    """accuracy = mean distance to the surface; completeness = GT points within 2 sigma of the cloud."""
    from scipy.spatial import cKDTree

    if len(xyz) == 0:
        return dict(points=0, accuracy=float("nan"), completeness=0.0, far=0.0)
    rng = np.random.default_rng(0)
    sub = xyz if len(xyz) <= sample else xyz[rng.choice(len(xyz), sample, replace=False)]
    dist = surface_distance(sub.astype(np.float64))
    tree = cKDTree(sub)
    near, _ = tree.query(gt_pts, k=1, distance_upper_bound=2 * sigma, workers=2)
    return dict(points=len(xyz), accuracy=float(dist.mean()), completeness=float(np.isfinite(near).mean()),
                far=float((dist > 5 * sigma).mean()))


# ------------------------------------------------------------------------------------ workspace
def write_workspace(sc: dict, root: Path) -> Path:
    """The scene as a gomvs workspace (sfm and depth stages committed through the Workspace API)."""
    from pipelines.workspace import Workspace

    ws = Workspace(root)
    run = ws.begin("sfm", {"synthetic": "analytic", "views": len(sc["cams"])}, {})
    for i, cam in enumerate(sc["cams"]):
        write_cam(run.out("cams", f"{view_name(i)}_cam.txt"), cam)
        write_image(run.out("images", f"{view_name(i)}.png"), sc["images"][i])
    write_pair(run.out("pair.txt"), {r: [(s, 1.0) for s in ss] for r, ss in sc["pairs"].items()})
    run.commit()
    run = ws.begin("depth", {"synthetic": "noisy-gt"}, {"sfm": ws.key("sfm")})
    for i in range(len(sc["cams"])):
        write_pfm(run.out("depth", f"{view_name(i)}.pfm"), sc["depths"][i])
        write_pfm(run.out("confidence", f"{view_name(i)}.pfm"), sc["confs"][i])
    run.commit()
    return root


def _child_fuse(ws_root: str, overrides: str) -> None:
    """Run in a fresh process: the real stage, then report time and peak RSS as JSON."""
    from pipelines import fusion
    from pipelines.workspace import Workspace

    t0 = time.perf_counter()
    fusion.run(Workspace(ws_root), fusion.make_conf("default", **json.loads(overrides)), force=True)
    dt = time.perf_counter() - t0
    m = Workspace(ws_root).manifest("fuse")
    # VmHWM, not ru_maxrss: Linux carries ru_maxrss over from the forking parent across exec.
    hwm = int(re.search(r"VmHWM:\s+(\d+)", Path("/proc/self/status").read_text()).group(1)) / 1024
    print(json.dumps(dict(seconds=dt, peak_mb=hwm, stats=m["stats"])))


def timed_stage(ws_root: Path, overrides: dict) -> dict:
    out = subprocess.run([sys.executable, __file__, "--child", str(ws_root), json.dumps(overrides)],
                         capture_output=True, text=True, check=True, cwd=REPO)
    return json.loads(out.stdout.strip().splitlines()[-1])


# ------------------------------------------------------------------------------------ release re-statement
def _read_cam(path: Path) -> tuple[np.ndarray, np.ndarray]:
    lines = Path(path).read_text().split("\n")
    E = np.array(" ".join(lines[1:5]).split(), np.float32).reshape(4, 4)
    K = np.array(" ".join(lines[7:10]).split(), np.float32).reshape(3, 3)
    return K, E


def _reproject_with_depth(depth_ref, K_ref, E_ref, depth_src, K_src, E_src):
    h, w = depth_ref.shape
    x_ref, y_ref = np.meshgrid(np.arange(w), np.arange(h))
    x_ref, y_ref = x_ref.reshape(-1), y_ref.reshape(-1)
    xyz_ref = np.linalg.inv(K_ref) @ (np.vstack((x_ref, y_ref, np.ones_like(x_ref))) * depth_ref.reshape(-1))
    xyz_src = (E_src @ np.linalg.inv(E_ref) @ np.vstack((xyz_ref, np.ones_like(x_ref))))[:3]
    k_xyz = K_src @ xyz_src
    xy_src = k_xyz[:2] / k_xyz[2:3]
    x_src = xy_src[0].reshape(h, w).astype(np.float32)
    y_src = xy_src[1].reshape(h, w).astype(np.float32)
    sampled = cv2.remap(depth_src, x_src, y_src, interpolation=cv2.INTER_LINEAR)
    xyz_src = np.linalg.inv(K_src) @ (np.vstack((xy_src, np.ones_like(x_ref))) * sampled.reshape(-1))
    xyz_re = (E_ref @ np.linalg.inv(E_src) @ np.vstack((xyz_src, np.ones_like(x_ref))))[:3]
    depth_re = xyz_re[2].reshape(h, w).astype(np.float32)
    k_re = K_ref @ xyz_re
    k_re[2:3][k_re[2:3] == 0] += 1e-5
    xy_re = k_re[:2] / k_re[2:3]
    return depth_re, xy_re[0].reshape(h, w), xy_re[1].reshape(h, w)


def release_dynamic_fusion(ws_root: Path, conf_thresh: float = 0.03, thres_view: int = 5,
                           rel_diff_base: float = 1 / 1300, dist_base: float = 1 / 4) -> dict:
    """The release's dynamic fusion, per pair in numpy/cv2 (reference for the speed ratio).

    Per reference view: read its depth, confidence, cam and image; for every source, read the source's
    depth and cam from disk, forward-backward reproject, test levels i = 2..10 (px < i/4, rel. depth
    < i/1300); keep count_10 >= thres_view or count_i >= i; depth = (ref + sum of sources consistent at
    level 10) / (count + 1). Photometric test: product confidence > conf_thresh.
    """
    ws = Path(ws_root)
    pairs = {}
    tok = (ws / "pair.txt").read_text().split()
    n, pos = int(tok[0]), 1
    for _ in range(n):
        r, m = int(tok[pos]), int(tok[pos + 1])
        pairs[r] = [int(t) for t in tok[pos + 2:pos + 2 + 2 * m:2]]
        pos += 2 + 2 * m
    xyzs, cols, views, pix = [], [], [], []
    for ref, srcs in pairs.items():
        K_r, E_r = _read_cam(ws / "cams" / f"{view_name(ref)}_cam.txt")
        img = cv2.cvtColor(cv2.imread(str(ws / "images" / f"{view_name(ref)}.png")), cv2.COLOR_BGR2RGB)
        d_ref = read_pfm(ws / "depth" / f"{view_name(ref)}.pfm")
        photo = read_pfm(ws / "confidence" / f"{view_name(ref)}.pfm") > conf_thresh
        h, w = d_ref.shape
        x_ref, y_ref = np.meshgrid(np.arange(w), np.arange(h))
        geo_sum = 0
        sums = [0] * (len(srcs) - 1)
        reproj = []
        for s in srcs:
            K_s, E_s = _read_cam(ws / "cams" / f"{view_name(s)}_cam.txt")
            d_src = read_pfm(ws / "depth" / f"{view_name(s)}.pfm")
            d_re, x_re, y_re = _reproject_with_depth(d_ref, K_r, E_r, d_src, K_s, E_s)
            dist = np.sqrt((x_re - x_ref) ** 2 + (y_re - y_ref) ** 2)
            with np.errstate(divide="ignore", invalid="ignore"):
                rel = np.abs(d_re - d_ref) / d_ref
            masks = [(dist < i * dist_base) & (rel < i * rel_diff_base) for i in range(2, 11)]
            for i in range(2, len(srcs) + 1):
                sums[i - 2] = sums[i - 2] + masks[i - 2].astype(np.int32)
            d_re[~masks[-1]] = 0
            geo_sum = geo_sum + masks[-1].astype(np.int32)
            reproj.append(d_re)
        d_avg = (sum(reproj) + d_ref) / (geo_sum + 1)
        geo = geo_sum >= thres_view
        for i in range(2, len(srcs) + 1):
            geo |= sums[i - 2] >= i
        keep = photo & geo
        x, y, d = x_ref[keep], y_ref[keep], d_avg[keep]
        cam_pts = np.linalg.inv(K_r) @ (np.vstack((x, y, np.ones_like(x))) * d)
        xyzs.append((np.linalg.inv(E_r) @ np.vstack((cam_pts, np.ones_like(x))))[:3].T)
        cols.append(img[keep])
        views.append(np.full(keep.sum(), ref))
        pix.append(np.flatnonzero(keep))
    return dict(xyz=np.concatenate(xyzs).astype(np.float32), rgb=np.concatenate(cols),
                view=np.concatenate(views), pixel=np.concatenate(pix))


# ------------------------------------------------------------------------------------ pycolmap baseline
def colmap_fusion(sc: dict, root: Path, max_depth_error: float = 0.01) -> tuple[np.ndarray, float]:
    """pycolmap.stereo_fusion (CPU) on the same depth maps: a COLMAP dense layout written by hand
    (text model whose 3-D points carry the view overlap COLMAP needs, .bin depth and normal maps)."""
    import pycolmap

    from pipelines.fusion import filters as ff
    from pipelines.io import read_ply

    pycolmap.logging.minloglevel = 2
    mvs = root / "colmap"
    for sub in ("sparse", "images", "stereo/depth_maps", "stereo/normal_maps"):
        (mvs / sub).mkdir(parents=True, exist_ok=True)
    cams, n = sc["cams"], len(sc["cams"])
    h, w = sc["depths"][0].shape
    with open(mvs / "sparse/cameras.txt", "w") as f:
        for i, c in enumerate(cams):
            f.write(f"{i + 1} PINHOLE {w} {h} {c.K[0, 0]} {c.K[1, 1]} {c.K[0, 2]} {c.K[1, 2]}\n")
    rng = np.random.default_rng(1)
    pts = gt_points(sc, step=8, every=1)
    pts = pts[rng.choice(len(pts), min(len(pts), 4000), replace=False)]
    obs = {i: [] for i in range(n)}  # image -> [(x, y, point id)]
    tracks = {p: [] for p in range(len(pts))}
    for i, c in enumerate(cams):
        cam = pts @ c.R.T + c.t
        uv = cam @ c.K.T
        uv = uv[:, :2] / uv[:, 2:]
        xi, yi = np.rint(uv[:, 0]).astype(int), np.rint(uv[:, 1]).astype(int)
        inside = (cam[:, 2] > 0) & (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
        vis = np.flatnonzero(inside)
        vis = vis[np.abs(sc["gt"][i][yi[vis], xi[vis]] - cam[vis, 2]) < 0.01 * cam[vis, 2]]
        for p in vis:
            tracks[p].append((i + 1, len(obs[i])))
            obs[i].append((uv[p, 0], uv[p, 1], p + 1))
    with open(mvs / "sparse/images.txt", "w") as f:
        for i, c in enumerate(cams):
            q = _quat(c.R)
            f.write(f"{i + 1} {q[0]} {q[1]} {q[2]} {q[3]} {c.t[0]} {c.t[1]} {c.t[2]} {i + 1} "
                    f"{view_name(i)}.png\n")
            f.write(" ".join(f"{x} {y} {p}" for x, y, p in obs[i]) + "\n")
    with open(mvs / "sparse/points3D.txt", "w") as f:
        for p, tr in tracks.items():
            if len(tr) >= 2:
                f.write(f"{p + 1} {pts[p, 0]} {pts[p, 1]} {pts[p, 2]} 128 128 128 0.1 "
                        + " ".join(f"{a} {b}" for a, b in tr) + "\n")
    import torch

    for i, c in enumerate(cams):
        cv2.imwrite(str(mvs / "images" / f"{view_name(i)}.png"),
                    cv2.cvtColor(sc["images"][i], cv2.COLOR_RGB2BGR))
        d = sc["depths"][i]
        name = f"{view_name(i)}.png.geometric.bin"
        pycolmap.DepthMap.from_array(d, 0.5, 15.0).write(str(mvs / "stereo/depth_maps" / name))
        nrm = ff.normals_at(torch.from_numpy(d), c.K, torch.arange(h * w)).numpy().reshape(3, h, w)
        nrm = nrm.transpose(1, 2, 0) * (d > 0)[..., None]  # camera frame, facing the camera (as COLMAP's)
        pycolmap.NormalMap.from_array(np.ascontiguousarray(nrm, np.float32)).write(
            str(mvs / "stereo/normal_maps" / name))
    (mvs / "stereo/fusion.cfg").write_text("".join(f"{view_name(i)}.png\n" for i in range(n)))
    opts = pycolmap.StereoFusionOptions()
    opts.num_threads = 2
    opts.max_depth_error = max_depth_error
    t0 = time.perf_counter()
    pycolmap.stereo_fusion(mvs / "fused.ply", mvs, input_type="geometric", options=opts, output_type="PLY")
    dt = time.perf_counter() - t0
    return read_ply(mvs / "fused.ply")["xyz"], dt


def _quat(R: np.ndarray) -> np.ndarray:
    """Rotation matrix -> (qw, qx, qy, qz)."""
    from scipy.spatial.transform import Rotation

    x, y, z, wq = Rotation.from_matrix(R).as_quat()
    return np.array([wq, x, y, z])


# ------------------------------------------------------------------------------------ main
def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--views", type=int, nargs="+", default=[25, 50, 100])
    ap.add_argument("--size", type=int, nargs=2, default=[640, 480])
    ap.add_argument("--sources", type=int, default=10)
    ap.add_argument("--rel-base", type=float, default=0.004,
                    help="dynamic relative-depth step (release 1/1300); 0.004 puts the loosest level "
                         "at 4 %%, matched to the 1 %% input noise. pycolmap gets max_depth_error = "
                         "10x this.")
    ap.add_argument("--release-max", type=int, default=50,
                    help="run the release re-statement up to this many views")
    ap.add_argument("--skip-colmap", action="store_true")
    ap.add_argument("--keep", type=Path, default=None, help="keep the workspaces here")
    args = ap.parse_args()
    base = args.keep or Path(tempfile.mkdtemp(prefix="bench_fusion_"))
    rows = []
    for n in args.views:
        sc = make_scene(n, tuple(args.size), args.sources)
        root = write_workspace(sc, base / f"ws{n}")
        sigma = 0.01 * float(np.median(np.concatenate([g[g > 0] for g in sc["gt"][::5]])))
        gtp = gt_points(sc)
        n_out = sum(int(o.sum()) for o in sc["outliers"])

        def outliers_kept(view, pixel, sc=sc, n_out=n_out):
            return sum(int(sc["outliers"][v].reshape(-1)[pixel[view == v]].sum())
                       for v in np.unique(view)) / n_out

        from pipelines import fusion
        from pipelines.io import read_ply

        res = timed_stage(root, {"dyn_depth_base": args.rel_base})
        cloud = read_ply(root / "fused.ply")
        s = score(cloud["xyz"], gtp, sigma)
        kept = float("nan")
        if n == min(args.views):  # provenance (which pixel each point came from) needs the in-memory API
            mem = fusion.fuse_arrays(sc["depths"], sc["confs"], sc["cams"], sc["images"], sc["pairs"],
                                     fusion.make_conf("default", dyn_depth_base=args.rel_base))
            kept = outliers_kept(mem["view"], mem["pixel"])
            del mem
        rows.append(dict(n=n, method="gomvs fuse (dynamic)", seconds=res["seconds"], peak_mb=res["peak_mb"],
                         **s, outliers_kept=kept, reads=res["stats"]["reads"]))
        del cloud
        if n <= args.release_max:
            t0 = time.perf_counter()
            rel = release_dynamic_fusion(root, rel_diff_base=args.rel_base)
            dt = time.perf_counter() - t0
            rows.append(dict(n=n, method="release dynamic_fusion (numpy)", seconds=dt, peak_mb=float("nan"),
                             **score(rel["xyz"], gtp, sigma),
                             outliers_kept=outliers_kept(rel["view"], rel["pixel"]),
                             reads=n * (args.sources + 1)))
            del rel
        if not args.skip_colmap:
            xyz, dt = colmap_fusion(sc, base / f"ws{n}", max_depth_error=10 * args.rel_base)
            rows.append(dict(n=n, method="pycolmap stereo_fusion", seconds=dt, peak_mb=float("nan"),
                             **score(xyz, gtp, sigma), outliers_kept=float("nan"), reads=float("nan")))
        print(f"[{n} views done; sigma = {sigma:.4f}]", file=sys.stderr, flush=True)
    hdr = (f"{'views':>5}  {'method':<31} {'time s':>7} {'peak MB':>8} {'points':>10} {'acc/sig':>8} "
           f"{'comp %':>7} {'far %':>6} {'outl %':>6} {'reads':>6}")
    print(f"\nsize {args.size[0]}x{args.size[1]}, {args.sources} sources, noise 1 % (sigma = 1 % of median "
          f"depth), 5 % outliers; acc = mean distance to the true surface / sigma; comp = GT points within "
          "2 sigma; far = points > 5 sigma off; outl = injected outlier pixels that survived; load "
          f"{os.getloadavg()[0]:.1f}")
    print(hdr)
    print("-" * len(hdr))
    for r in rows:
        print(f"{r['n']:>5}  {r['method']:<31} {r['seconds']:>7.1f} {r['peak_mb']:>8.0f} {r['points']:>10,} "
              f"{r['accuracy'] / sigma:>8.2f} {100 * r['completeness']:>7.1f} {100 * r['far']:>6.2f} "
              f"{100 * r['outliers_kept']:>6.2f} {r['reads']:>6}")


if __name__ == "__main__":
    if len(sys.argv) >= 2 and sys.argv[1] == "--child":
        _child_fuse(sys.argv[2], sys.argv[3])
    else:
        main()
