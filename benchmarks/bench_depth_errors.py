"""Where the training-free depth is wrong, by cause: a workspace's maps and fused cloud against a synthetic
scene's exact GT (issues #12 and #16: the wrong points of the fused cloud).

For the confident pixels of every view (confidence above the workspace's fusion threshold) and for the
points of the cloud fused in memory with the default rules, split by:

  slant     angle between the GT normal and the viewing ray (grazing surfaces: the sweep's 5x5 window is
            fronto-parallel, PatchMatch's slanted one has to undo that)
  texture   standard deviation of the reference luma in a 5x5 window (weak texture: the depth there comes
            from the coarse stages, the planes and the neighbours, not from a match of its own)
  seen by   how many of the other views see the pixel's GT point (GT depth round trip within 1 %): a
            depth no other view sees cannot be confirmed by anything but a shared mistake
  count     (cloud only) the views fusion found consistent with the point

and prints for each bin its share, the share of it farther than 2 cm (in the issue's 5-10 m units, so
x extent/10 on a street or room) and that bin's share of all far points. Pixels: median relative error
and share beyond 2 % of depth as well. Then ALL GT pixels (any confidence, no depth = a miss, as
bench_mvs.py's px<1%) by slant: the share within 1 % and 0.5 % and the median error per bin.

  python benchmarks/bench_depth_errors.py --workspace WS --scene SCENE
WS is a workspace the scene was imported into (`gomvs import SCENE -w WS`, `gomvs depth`), e.g. one of
`benchmarks/bench_mvs.py`'s under its --cache.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from scipy.ndimage import uniform_filter

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

from pipelines import io  # noqa: E402

SLANT = [0, 40, 55, 70, 80, 91]
TEXTURE = [0, 0.003, 0.005, 0.01, 0.02, 1]
SEEN = [-1, 0, 1, 2, 3, 5, 1000]
COUNT = [0, 3, 4, 6, 1000]


def seen_by(cams: dict, gts: dict, v: int) -> np.ndarray:
    """[H,W] int: how many other views see view v's GT point at each pixel (-1 where v sees no surface)."""
    g = gts[v]
    H, W = g.shape
    ys, xs = np.nonzero(g > 0)
    cam = cams[v]
    X = cam.R.T @ (np.linalg.inv(cam.K) @ np.stack([xs, ys, np.ones_like(xs)]) * g[ys, xs] - cam.t[:, None])
    n = np.zeros(len(xs), int)
    for u, cu in cams.items():
        if u == v:
            continue
        q = cu.R @ X + cu.t[:, None]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = cu.K @ q
            x, y = np.round(uv[0] / q[2]), np.round(uv[1] / q[2])
        hu, wu = gts[u].shape
        ok = (q[2] > 0) & (x >= 0) & (x < wu) & (y >= 0) & (y < hu)
        z = np.zeros(len(xs))
        z[ok] = gts[u][y[ok].astype(int), x[ok].astype(int)]
        n += ok & (np.abs(z - q[2]) < 0.01 * q[2])
    out = np.full((H, W), -1)
    out[ys, xs] = n
    return out


def view_causes(scene: Path, v: int, cam, shape) -> dict:
    """Per pixel of view v: slant [H,W] (degrees), texture [H,W] (luma std), ray norm [H,W]."""
    H, W = shape
    n = np.load(scene / "gt" / "normals" / f"{v:08d}.npy") * 2 - 1
    ys, xs = np.mgrid[0:H, 0:W]
    r = (np.linalg.inv(cam.K) @ np.stack([xs.ravel(), ys.ravel(), np.ones(H * W)])).reshape(3, H, W)
    rn = np.linalg.norm(r, axis=0)
    cos = np.abs((r / rn * n).sum(0))
    img = io.read_image(scene / "images" / f"{v:08d}.png").astype(np.float32) / 255
    gray = img[..., :3] @ np.array([0.299, 0.587, 0.114], np.float32) if img.ndim == 3 else img
    m1, m2 = uniform_filter(gray, 5), uniform_filter(gray * gray, 5)
    return {"slant": np.degrees(np.arccos(np.clip(cos, 0, 1))), "texture": np.sqrt(np.clip(m2 - m1 * m1, 0, None)),
            "cos": cos, "rn": rn}


def table(name: str, x: np.ndarray, bins, far: np.ndarray, extra=None) -> None:
    for lo, hi in zip(bins[:-1], bins[1:]):
        s = (x >= lo) & (x < hi)
        if not s.any():
            continue
        line = (f"  {name:<8} [{lo:g}, {hi:g})  share {s.mean():.3f}  far {far[s].mean():.3f}  "
                f"of all far {np.sum(far & s) / max(far.sum(), 1):.3f}")
        if extra is not None:
            e = extra[s]
            line += f"  med|err| {100 * np.median(e):.2f} %  <1 % {np.mean(e < 0.01):.3f}  >2 % {np.mean(e > 0.02):.3f}"
        print(line)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--workspace", required=True, type=Path)
    ap.add_argument("--scene", required=True, type=Path, help="the synthetic scene (gomvs synth) with gt/")
    args = ap.parse_args()
    from bench_mvs import conf_thresh

    from pipelines.fusion import fuse, make_conf, resolve_auto
    from pipelines.fusion.stream import pairs_dict
    from pipelines.fusion.views import MemorySink, WorkspaceSource
    from pipelines.mesh.metrics import distance_to_mesh
    from pipelines.workspace import Workspace

    ws, scene = args.workspace, args.scene
    info = json.loads((scene / "gt" / "scene.json").read_text())
    tau = 0.02 * info["extent"] / float(np.clip(info["extent"], 5.0, 10.0))
    views = sorted(int(p.name[:8]) for p in (scene / "cams").glob("*_cam.txt"))
    cams = {v: io.read_cam(scene / "cams" / f"{v:08d}_cam.txt") for v in views}
    gts = {v: io.read_pfm(scene / "gt" / "depth" / f"{v:08d}.pfm") for v in views}
    thr = conf_thresh(ws)

    px = {k: [] for k in ("slant", "texture", "seen", "err", "dist")}
    every = {k: [] for k in ("slant", "err")}  # all GT pixels (a missing depth: an infinite error)
    causes, seen = {}, {}
    for v in views:
        g = gts[v]
        d, c = io.read_pfm(ws / "depth" / f"{v:08d}.pfm"), io.read_pfm(ws / "confidence" / f"{v:08d}.pfm")
        if d.shape != g.shape:
            raise SystemExit(f"{ws}: depth maps are {d.shape}, the scene's GT {g.shape}; use a workspace of this scene")
        causes[v], seen[v] = view_causes(scene, v, cams[v], g.shape), seen_by(cams, gts, v)
        k = (g > 0) & (d > 0) & (c > thr)
        every["slant"].append(causes[v]["slant"][g > 0])
        every["err"].append(np.where(d > 0, np.abs(d - g) / np.maximum(g, 1e-12), np.inf)[g > 0])
        px["slant"].append(causes[v]["slant"][k])
        px["texture"].append(causes[v]["texture"][k])
        px["seen"].append(seen[v][k])
        px["err"].append(np.abs(d - g)[k] / g[k])
        # distance of the pixel's point to the GT surface's tangent plane
        px["dist"].append((np.abs(d - g) * causes[v]["rn"] * causes[v]["cos"])[k])
    P = {k: np.concatenate(a) for k, a in px.items()}
    far = P["dist"] > tau
    print(f"{ws.name}: {len(far)} confident pixels, median error {100 * np.median(P['err']):.3f} %, within 1 % "
          f"{np.mean(P['err'] < 0.01):.3f}, beyond 2 % {np.mean(P['err'] > 0.02):.3f}, farther than "
          f"{tau:.4f} (2 cm at the issue's scale) {far.mean():.3f}")
    table("slant", P["slant"], SLANT, far, P["err"])
    table("texture", P["texture"], TEXTURE, far, P["err"])
    table("seen by", P["seen"], SEEN, far, P["err"])
    A = {k: np.concatenate(a) for k, a in every.items()}
    print(f"\nall {len(A['err'])} GT pixels (any confidence; no depth = a miss): within 1 % "
          f"{np.mean(A['err'] < 0.01):.3f}, median {100 * np.median(A['err']):.3f} %")
    for lo, hi in zip(SLANT[:-1], SLANT[1:]):
        s = (A["slant"] >= lo) & (A["slant"] < hi)
        if s.any():
            print(f"  slant    [{lo:g}, {hi:g})  share {s.mean():.3f}  within 1 % {np.mean(A['err'][s] < 0.01):.3f}  "
                  f"within 0.5 % {np.mean(A['err'][s] < 0.005):.3f}  median {100 * np.median(A['err'][s]):.3f} %")

    w = Workspace(ws)
    sink = MemorySink()
    conf = resolve_auto(make_conf(conf_thresh=thr), w.manifest("depth")["method"])
    fuse(WorkspaceSource(w, True), pairs_dict(w.pairs()), conf, sink)
    cloud = sink.result()
    mesh = io.read_ply(scene / "gt" / "mesh.ply")
    dist = distance_to_mesh(cloud["xyz"].astype(np.float64), mesh["xyz"], mesh["faces"])
    far = dist > tau
    C = {k: np.full(len(dist), -1.0) for k in ("slant", "texture", "seen")}
    for v in views:
        s = np.flatnonzero(cloud["view"] == v)
        W = gts[v].shape[1]
        y, x = cloud["pixel"][s] // W, cloud["pixel"][s] % W
        for k in ("slant", "texture"):
            C[k][s] = causes[v][k][y, x]
        C["seen"][s] = seen[v][y, x]
    print(f"\nfused cloud: {len(dist)} points, farther than {tau:.4f}: {far.mean():.3f} (P@2 at the issue's scale "
          f"{1 - far.mean():.3f}), farther than 5x: {np.mean(dist > 5 * tau):.4f}")
    table("slant", C["slant"], SLANT, far)
    table("texture", C["texture"], TEXTURE, far)
    table("seen by", C["seen"], SEEN, far)
    table("count", cloud["count"].astype(float), COUNT, far)


if __name__ == "__main__":
    main()
