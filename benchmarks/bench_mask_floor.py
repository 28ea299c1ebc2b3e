"""The floor of the DTU mask-precision measure: what exact depth scores on rendered object scenes.

bench_mvs.py scores `dtu-scan24-masks` by the share of fused points that project inside the object
mask of every view whose frame they fall in (rounded to the nearest pixel). A surface that some view
sees edge-on (a facade, a table edge) projects onto that view's silhouette, so even an exact point
there lands on a background pixel about half the time: the measure has a floor below 1 that depends
on the geometry and the resolution, not on the depth method. This script measures that floor.

Per rendered object scene (pipelines.synth, the sky as background, the silhouette = GT depth > 0):

  exact     every GT pixel of every view back-projected with its exact depth (optionally times
            1 + N(0, noise)), scored exactly as bench_mvs scores DTU: the measure's floor;
  fused     with --ws: the fused cloud of a bench_mvs workspace of that scene, scored the same way,
            and how much of its outside share is within 1 cm of the GT surface (right points that the
            measure counts as out).

    python benchmarks/bench_mask_floor.py --seeds 5,6,7 --size 800 600            # ~3 min quiet
    python benchmarks/bench_mask_floor.py --scene CACHE/object-plain-s9900-640x480-v16 \\
        --ws CACHE/ws-object-plain-s9900-640x480-v16-classic                      # a bench_mvs cloud
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from pipelines import io


def inside_all(pts: np.ndarray, cams: list, masks: list[np.ndarray]) -> np.ndarray:
    """[N] bool: the point projects (nearest pixel) inside the mask of every view it falls in."""
    inside = np.ones(len(pts), bool)
    for cam, m in zip(cams, masks):
        H, W = m.shape
        pc = pts @ cam.extrinsic[:3, :3].T + cam.extrinsic[:3, 3]
        uv = pc @ np.asarray(cam.K, np.float64).T
        with np.errstate(divide="ignore", invalid="ignore"):
            x, y = np.round(uv[:, 0] / pc[:, 2]), np.round(uv[:, 1] / pc[:, 2])
        fr = (pc[:, 2] > 0) & (x >= 0) & (x < W) & (y >= 0) & (y < H)
        inside[fr] &= m[y[fr].astype(np.int64), x[fr].astype(np.int64)]
    return inside


def exact_points(depths: list[np.ndarray], cams: list, noise: float, rng) -> np.ndarray:
    """[N,3] world points of every pixel with GT depth, depth scaled by 1 + N(0, noise)."""
    out = []
    for d, cam in zip(depths, cams):
        ys, xs = np.nonzero(d > 0)
        z = d[ys, xs].astype(np.float64) * (1 + rng.normal(0, noise, len(xs)) if noise else 1)
        pc = np.linalg.inv(np.asarray(cam.K, np.float64)) @ np.stack([xs, ys, np.ones_like(xs)]) * z
        Ei = np.linalg.inv(cam.extrinsic)
        out.append((Ei[:3, :3] @ pc + Ei[:3, 3:]).T)
    return np.concatenate(out)


def report(name: str, depths, cams, noises, ws: Path | None = None, mesh: Path | None = None) -> None:
    masks = [d > 0 for d in depths]
    rng = np.random.default_rng(0)
    for noise in noises:
        p = inside_all(exact_points(depths, cams, noise, rng), cams, masks).mean()
        print(f"{name:<34} exact depth{f' +{noise * 100:.2f} % noise' if noise else '':<15} mask "
              f"precision {p:.4f}",
              flush=True)
    if ws is not None:
        pts = io.read_ply(ws / "fused.ply")["xyz"].astype(np.float64)
        ins = inside_all(pts, cams, masks)
        line = f"{name:<34} {'fused (' + ws.name[-24:] + ')':<26} mask precision {ins.mean():.4f}"
        if mesh is not None and mesh.is_file():
            import open3d as o3d

            scene = o3d.t.geometry.RaycastingScene()
            scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(o3d.io.read_triangle_mesh(str(mesh))))
            dist = scene.compute_distance(o3d.core.Tensor(pts[~ins].astype(np.float32))).numpy()
            line += f"; of its outside points {(dist < 0.01).mean():.2f} lie within 1 cm of the GT surface"
        print(line, flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", default="5,6,7", help="object scenes to render (comma-separated seeds)")
    ap.add_argument("--size", type=int, nargs=2, default=(800, 600), metavar=("W", "H"))
    ap.add_argument("--views", type=int, default=16)
    ap.add_argument("--noise", default="0,0.001", help="relative depth noise levels for the exact points")
    ap.add_argument("--scene", type=Path, help="a rendered scene folder (bench_mvs cache) instead of --seeds")
    ap.add_argument("--ws", type=Path, help="with --scene: a workspace of it whose fused.ply to score")
    args = ap.parse_args()
    noises = [float(x) for x in args.noise.split(",")]
    if args.scene is not None:
        cams = [io.read_cam(p) for p in sorted((args.scene / "cams").glob("*_cam.txt"))]
        depths = [io.read_pfm(p) for p in sorted((args.scene / "gt" / "depth").glob("*.pfm"))]
        report(args.scene.name, depths, cams, noises, args.ws, args.scene / "gt" / "mesh.ply")
        return
    from pipelines.synth.scene import render_sample

    for seed in (int(s) for s in args.seeds.split(",")):
        s = render_sample("object", seed=seed, views=args.views, size=tuple(args.size), shadows=False)
        report(f"object s{seed} {args.size[0]}x{args.size[1]} v{args.views}", list(s["depth"]), s["cams"],
               noises)


if __name__ == "__main__":
    main()
