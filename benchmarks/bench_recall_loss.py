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
over the view's 80th GT percentile), else ``near``. The shares are of all GT pixels.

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

from pipelines import io  # noqa: E402

CLASSES = ("fused", "fusedbad", "none", "wrong", "unconf", "dropped")
SURFACES = ("uniform", "weak", "textured", "slant", "far", "near")


def fused_pixels(ws: Path) -> dict[int, np.ndarray]:
    """Per view the flat pixel indices whose depth fusion kept (default fusion, in memory)."""
    from pipelines.fusion import fuse, make_conf, resolve_auto
    from pipelines.fusion.stream import pairs_dict
    from pipelines.fusion.views import MemorySink, WorkspaceSource
    from pipelines.workspace import Workspace

    w = Workspace(ws)
    man = w.manifest("depth")
    conf = resolve_auto(make_conf(conf_thresh=float(man["fusion_conf_thresh"])), man["method"])
    sink = MemorySink()
    fuse(WorkspaceSource(w, True), pairs_dict(w.pairs()), conf, sink)
    c = sink.result()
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


def analyse(scene: Path, ws: Path) -> np.ndarray:
    """[len(CLASSES), len(SURFACES)] pixel counts pooled over views."""
    from pipelines.workspace import Workspace

    w = Workspace(ws)
    thr = float(w.manifest("depth")["fusion_conf_thresh"])
    kept = fused_pixels(ws)
    table = np.zeros((len(CLASSES), len(SURFACES)), np.int64)
    for cam_path in sorted((scene / "cams").glob("*_cam.txt")):
        v = int(cam_path.name[:8])
        name = f"{v:08d}"
        g = io.read_pfm(scene / "gt" / "depth" / f"{name}.pfm")
        d = io.read_pfm(ws / "depth" / f"{name}.pfm")
        c = io.read_pfm(ws / "confidence" / f"{name}.pfm")
        assert d.shape == g.shape, "bench_recall_loss reads maps at the scene's size"
        img = io.read_image(scene / "images" / f"{name}.png")
        nrm = np.load(scene / "gt" / "normals" / f"{name}.npy")
        tex, geo = surface_of(img, nrm, g, io.read_cam(cam_path).K)
        m = g > 0
        good = np.abs(d - g) < 0.01 * np.maximum(g, 1e-12)
        fk = np.zeros(g.size, bool)
        fk[kept.get(v, np.zeros(0, np.int64))] = True
        fk = fk.reshape(g.shape)
        cls = np.select([fk & good, fk, d <= 0, ~good, c <= thr], [0, 1, 2, 3, 4], 5)
        np.add.at(table, (cls[m], tex[m]), 1)
        np.add.at(table, (cls[m], geo[m]), 1)
    return table


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("scene", type=Path)
    ap.add_argument("ws", type=Path, nargs="+")
    args = ap.parse_args()
    for ws in args.ws:
        t = analyse(args.scene, ws)
        share = t / t[:, :3].sum()
        print(f"{ws.name}: {t[:, :3].sum()} GT pixels; shares of all (rows: fate, columns: surface)")
        print(f"  {'':<10}" + "".join(f"{s:>8}" for s in SURFACES) + f"{'all':>8}")
        for i, c in enumerate(CLASSES):
            print(f"  {c:<10}" + "".join(f"{x:8.3f}" for x in share[i]) + f"{share[i, :3].sum():8.3f}")
        print(f"  {'all':<10}" + "".join(f"{x:8.3f}" for x in share.sum(0)) + f"{1.0:8.3f}")
        print("  lost within each surface (share of its pixels not fused within 1 %): " + ", ".join(
            f"{s} {1 - share[0, j] / max(share[:, j].sum(), 1e-12):.3f}" for j, s in enumerate(SURFACES)))


if __name__ == "__main__":
    main()
