"""Depth maps "made by another tool" from a synthetic scene's GT, in the layouts `gomvs import` reads,
and the GT measures of a fused cloud (tests/cameras/test_import_depth.py, benchmarks/bench_import_depth.py)."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
from helpers import write_colmap_model

from pipelines.colmap_array import write_colmap_array
from pipelines.io import read_cam, read_pfm, read_ply, write_pfm

SIGMA = 0.003  # relative depth noise of the "other tool"


def noisy(gt: np.ndarray, rng, outliers: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """GT depth with relative Gaussian noise and a share of gross outliers, and a confidence that
    is low (below the release's 0.03) exactly on the outliers."""
    d = gt * (1 + SIGMA * rng.standard_normal(gt.shape))
    bad = (rng.random(gt.shape) < outliers) & (gt > 0)
    d[bad] *= rng.uniform(0.7, 1.3, int(bad.sum()))
    conf = np.where(bad, 0.01, rng.uniform(0.6, 1.0, gt.shape))
    return d.astype(np.float32), np.where(gt > 0, conf, 0).astype(np.float32)


def release_output(scene: Path, out: Path, step: int = 1, seed: int = 0) -> Path:
    """A scan folder as the GoMVS release's test script leaves it (reference/gomvs.md 3.3): images/, cams/
    (line 11 written as '0.0 0.0 0.0 0.0'), pair.txt, depth_est/ and confidence/ with the _1/_2/_3
    stage files; depth maps every ``step``-th pixel (half resolution with 2: exact under K scaling)."""
    rng = np.random.default_rng(seed)
    shutil.copytree(scene / "images", out / "images")
    shutil.copy(scene / "pair.txt", out / "pair.txt")
    (out / "cams").mkdir()
    for p in sorted((scene / "cams").glob("*_cam.txt")):
        lines = p.read_text().strip().splitlines()
        (out / "cams" / p.name).write_text("\n".join(lines[:-1] + ["0.0 0.0 0.0 0.0"]) + "\n")
        v = p.name[:8]
        gt = read_pfm(scene / "gt" / "depth" / f"{v}.pfm")[::step, ::step]
        d, c = noisy(gt, rng)
        write_pfm(out / "depth_est" / f"{v}.pfm", d)
        write_pfm(out / "confidence" / f"{v}.pfm", c)
        for k in (1, 2, 3):
            write_pfm(out / "confidence" / f"{v}_{k}.pfm", np.cbrt(c))
    return out


def mesh_distance(scene: Path, xyz: np.ndarray) -> np.ndarray:
    import open3d as o3d

    m = read_ply(scene / "gt" / "mesh.ply")
    rs = o3d.t.geometry.RaycastingScene()
    rs.add_triangles(o3d.core.Tensor(m["xyz"].astype(np.float32)), o3d.core.Tensor(m["faces"].astype(np.uint32)))
    return rs.compute_distance(o3d.core.Tensor(xyz.astype(np.float32))).numpy()


def completeness(scene: Path, xyz: np.ndarray, tol: float) -> float:
    """Share of the GT surface seen by >= 2 views that has a fused point within ``tol``."""
    from scipy.spatial import cKDTree

    gt = read_ply(scene / "gt" / "points.ply")
    pts = gt["xyz"][gt["n_views"] >= 2]
    return float(np.mean(cKDTree(xyz).query(pts)[0] < tol))


def footprint(scene: Path, step: int) -> float:
    """Spacing of a depth map's samples on the surface at the median depth (completeness is bound by it)."""
    return step * scale_of(scene) / read_cam(scene / "cams" / "00000000_cam.txt").K[0, 0]


def scale_of(scene: Path) -> float:
    """Median GT depth: the noise is SIGMA times this."""
    d = np.concatenate([read_pfm(p).ravel() for p in sorted((scene / "gt" / "depth").glob("*.pfm"))])
    return float(np.median(d[d > 0]))


def colmap_dense(scene: Path, out: Path, seed: int = 0) -> Path:
    """A COLMAP dense workspace: images/, sparse/ (PINHOLE) and stereo/depth_maps/NAME.geometric.bin
    (noisy GT, full resolution, no confidence: COLMAP writes none)."""
    write_colmap_model(scene, out, "PINHOLE", binary=True)
    rng = np.random.default_rng(seed)
    for p in sorted((scene / "gt" / "depth").glob("*.pfm")):
        d, _ = noisy(read_pfm(p), rng, outliers=0.0)
        write_colmap_array(out / "stereo" / "depth_maps" / f"view_{p.stem[-3:]}.png.geometric.bin", d)
    return out
