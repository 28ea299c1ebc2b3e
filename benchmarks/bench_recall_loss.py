"""Where the training-free method loses completeness: every GT pixel of a benchmarked workspace, by fate.

For a synthetic scene and a workspace that `bench_mvs.py` ran on it (import -> depth -> fuse), each
GT pixel of every view falls in the first class that holds:

  fused     the view's own depth there became a fused point (fusion kept it), within 1 % of GT
  fusedbad  it became a fused point, but more than 1 % off
  none      no estimate (depth 0)
  wrong     an estimate more than 1 % off (not confident, or confident but fusion dropped it)
  unconf    within 1 % but its confidence is at or under the fusion threshold
  dropped   within 1 % and confident, but fusion's multi-view test dropped it

and each class is split by surface, twice: by texture, the image's 7x7 window std (intensities in
[0,1]) under 0.002 (``uniform``: half an 8-bit step), under 0.006 (``weak``) or above (``textured``);
by geometry, ``slant`` (GT normal more than 60 degrees off the viewing ray), else ``far`` (depth
over the view's 80th GT percentile), else ``near``. The shares are of all GT pixels. A second table
splits the same fates by how many of the other views see the pixel's GT point (bench_depth_errors.seen_by;
``in4src``: the share of those pixels that at least one of the reference's 4 best pair.txt sources sees).

Then the fused cloud's recall at 1/2/5 (scene units, as bench_mvs's F) against two oracle clouds, GT depth
lifted at every GT pixel of every view (what the views' resolution allows) and at only the pixels fusion
kept (what the kept pixels allow, with exact depth), split by the GT points' n_views: the gap between the
cloud and the second oracle is depth error, between the oracles lost pixels, and under the first the
pixel grid itself (surface seen at grazing angles or by few views has too few pixels per area).

  python benchmarks/bench_recall_loss.py SCENE WS [WS ...]
  e.g. SCENE=/tmp/bench_mvs/street-hard-s10100-640x480-v16 WS=/tmp/bench_mvs/ws-street-hard-s10100-640x480-v16-classic
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

from pipelines import io  # noqa: E402

CLASSES = ("fused", "fusedbad", "none", "wrong", "unconf", "dropped")
SURFACES = ("uniform", "weak", "textured", "slant", "far", "near")
SEEN = ("0", "1", "2", "3-4", "5+")  # other views that see the pixel's GT point
SEEN_EDGES = (1, 2, 3, 5)


def fused_cloud(ws: Path) -> dict:
    """The workspace fused in memory with the default rules (MemorySink.result: xyz, view, pixel, ..)."""
    from pipelines.fusion import fuse, make_conf, resolve_auto
    from pipelines.fusion.stream import pairs_dict
    from pipelines.fusion.views import MemorySink, WorkspaceSource
    from pipelines.workspace import Workspace

    w = Workspace(ws)
    man = w.manifest("depth")
    conf = resolve_auto(make_conf(conf_thresh=float(man["fusion_conf_thresh"])), man["method"])
    sink = MemorySink()
    fuse(WorkspaceSource(w, True), pairs_dict(w.pairs()), conf, sink)
    return sink.result()


def fused_pixels(c: dict) -> dict[int, np.ndarray]:
    """Per view the flat pixel indices whose depth fusion kept."""
    return {int(v): c["pixel"][c["view"] == v] for v in np.unique(c["view"])}


def surface_of(img: np.ndarray, normal: np.ndarray, gt: np.ndarray, K: np.ndarray) -> np.ndarray:
    """([h,w] texture index 0-2, [h,w] geometry index 3-5) into SURFACES (the module docstring)."""
    import cv2

    gray = img.astype(np.float64).mean(-1) / 255.0 if img.ndim == 3 else img / 255.0
    mu = cv2.blur(gray, (7, 7))
    sd = np.sqrt(np.maximum(cv2.blur(gray * gray, (7, 7)) - mu * mu, 0))
    h, w = gt.shape
    ys, xs = np.mgrid[0:h, 0:w]
    ray = np.linalg.solve(K, np.stack([xs.ravel(), ys.ravel(), np.ones(h * w)])).T.reshape(h, w, 3)
    ray /= np.linalg.norm(ray, axis=-1, keepdims=True)
    n = normal.transpose(1, 2, 0) * 2 - 1
    cos = np.abs((n * ray).sum(-1))
    far = gt > np.percentile(gt[gt > 0], 80) if (gt > 0).any() else np.zeros_like(gt, bool)
    tex = np.where(sd < 0.002, 0, np.where(sd < 0.006, 1, 2))
    geo = np.where(cos < 0.5, 3, np.where(far, 4, 5))
    return tex, geo


def analyse(scene: Path, ws: Path, cloud: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixel counts pooled over views: [len(CLASSES), len(SURFACES)], [len(CLASSES), len(SEEN)], and
    [len(SEEN)] of them that one of the 4 best sources sees."""
    from bench_depth_errors import seen_by

    from pipelines.workspace import Workspace

    w = Workspace(ws)
    thr = float(w.manifest("depth")["fusion_conf_thresh"])
    kept = fused_pixels(cloud)
    table = np.zeros((len(CLASSES), len(SURFACES)), np.int64)
    by_seen = np.zeros((len(CLASSES), len(SEEN)), np.int64)
    in_src = np.zeros(len(SEEN), np.int64)
    cams = {int(p.name[:8]): io.read_cam(p) for p in sorted((scene / "cams").glob("*_cam.txt"))}
    gts = {v: io.read_pfm(scene / "gt" / "depth" / f"{v:08d}.pfm") for v in cams}
    pairs = w.pairs()
    for v, cam in cams.items():
        name = f"{v:08d}"
        g = gts[v]
        d = io.read_pfm(ws / "depth" / f"{name}.pfm")
        c = io.read_pfm(ws / "confidence" / f"{name}.pfm")
        assert d.shape == g.shape, "bench_recall_loss reads maps at the scene's size"
        img = io.read_image(scene / "images" / f"{name}.png")
        nrm = np.load(scene / "gt" / "normals" / f"{name}.npy")
        tex, geo = surface_of(img, nrm, g, cam.K)
        m = g > 0
        good = np.abs(d - g) < 0.01 * np.maximum(g, 1e-12)
        fk = np.zeros(g.size, bool)
        fk[kept.get(v, np.zeros(0, np.int64))] = True
        fk = fk.reshape(g.shape)
        cls = np.select([fk & good, fk, d <= 0, ~good, c <= thr], [0, 1, 2, 3, 4], 5)
        np.add.at(table, (cls[m], tex[m]), 1)
        np.add.at(table, (cls[m], geo[m]), 1)
        seen = np.digitize(seen_by(cams, gts, v), SEEN_EDGES)  # bin j holds SEEN[j]
        np.add.at(by_seen, (cls[m], seen[m]), 1)
        near = [v] + [s for s, _ in pairs[v]][:4]
        seen4 = seen_by({u: cams[u] for u in near}, {u: gts[u] for u in near}, v) > 0
        np.add.at(in_src, seen[m], seen4[m])
    return table, by_seen, in_src


def lifted(scene: Path, pixels: dict[int, np.ndarray] | None) -> np.ndarray:
    """[N,3] world points of GT depth at every GT pixel (pixels None) or at the given flat pixels per view."""
    out = []
    for p in sorted((scene / "cams").glob("*_cam.txt")):
        v, cam = int(p.name[:8]), io.read_cam(p)
        g = io.read_pfm(scene / "gt" / "depth" / f"{v:08d}.pfm")
        keep = g > 0
        if pixels is not None:
            sel = np.zeros(g.size, bool)
            sel[pixels.get(v, np.zeros(0, np.int64))] = True
            keep &= sel.reshape(g.shape)
        ys, xs = np.nonzero(keep)
        X = cam.R.T @ (np.linalg.inv(cam.K) @ np.stack([xs, ys, np.ones_like(xs)]) * g[ys, xs] - cam.t[:, None])
        out.append(X.T)
    return np.concatenate(out)


def oracle_recall(scene: Path, cloud: dict) -> None:
    """Print the cloud's recall against the two oracle clouds (module docstring), by GT points' n_views."""
    from scipy.spatial import cKDTree

    gt = io.read_ply(scene / "gt" / "points.ply")
    nv = np.asarray(gt["n_views"])
    pts, nv = gt["xyz"][nv >= 2], nv[nv >= 2]  # bench_depth.fscore's GT points
    taus = (0.01, 0.02, 0.05)
    rows = {name: cKDTree(np.asarray(c, np.float64)).query(pts, distance_upper_bound=2 * taus[-1])[0]
            for name, c in (("cloud", cloud["xyz"]), ("GT depth, every pixel", lifted(scene, None)),
                            ("GT depth, fused pixels", lifted(scene, fused_pixels(cloud))))}
    bins = [(2, 3), (3, 5), (5, 8), (8, 1000)]
    print("  recall at 1/2/5 (scene units) of the GT points seen by >= 2 views; by their n_views "
          + ", ".join(f"[{a},{b}) {np.mean((nv >= a) & (nv < b)):.3f}" for a, b in bins) + " of the points")
    for name, d in rows.items():
        print(f"  {name:<24}" + "/".join(f"{np.mean(d < t):.3f}" for t in taus) + "   at 1: "
              + " ".join(f"{np.mean(d[(nv >= a) & (nv < b)] < taus[0]):.3f}" for a, b in bins))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("scene", type=Path)
    ap.add_argument("ws", type=Path, nargs="+")
    args = ap.parse_args()
    for ws in args.ws:
        cloud = fused_cloud(ws)
        t, by_seen, in_src = analyse(args.scene, ws, cloud)
        share = t / t[:, :3].sum()
        print(f"{ws.name}: {t[:, :3].sum()} GT pixels; shares of all (rows: fate, columns: surface)")
        print(f"  {'':<10}" + "".join(f"{s:>8}" for s in SURFACES) + f"{'all':>8}")
        for i, c in enumerate(CLASSES):
            print(f"  {c:<10}" + "".join(f"{x:8.3f}" for x in share[i]) + f"{share[i, :3].sum():8.3f}")
        print(f"  {'all':<10}" + "".join(f"{x:8.3f}" for x in share.sum(0)) + f"{1.0:8.3f}")
        print("  lost within each surface (share of its pixels not fused within 1 %): " + ", ".join(
            f"{s} {1 - share[0, j] / max(share[:, j].sum(), 1e-12):.3f}" for j, s in enumerate(SURFACES)))
        n = by_seen.sum(0)
        print("  by how many other views see the point:\n"
              f"  {'':<10}" + "".join(f"{'seen ' + s:>9}" for s in SEEN))
        for i, c in enumerate(CLASSES):
            print(f"  {c:<10}" + "".join(f"{x:9.3f}" for x in by_seen[i] / n.sum()))
        print(f"  {'all':<10}" + "".join(f"{x:9.3f}" for x in n / n.sum()))
        print(f"  {'lost':<10}" + "".join(f"{1 - by_seen[0, j] / max(n[j], 1):9.3f}" for j in range(len(SEEN))))
        print(f"  {'in4src':<10}" + "".join(f"{in_src[j] / max(n[j], 1):9.3f}" for j in range(len(SEEN))))
        oracle_recall(args.scene, cloud)


if __name__ == "__main__":
    main()
