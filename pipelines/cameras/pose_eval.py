"""Measures of a camera set against known true cameras, for `--refine-poses`' test and benchmark.

A rendered scene (pipelines.synth layout: `cams/`, `gt/depth/`) or calibrated views give the truth;
`perturbed` makes the wrong cams a tracker would give; `displacement` says how far (in pixels) a
camera set projects the true surface from where the true cams do, as imported or after the best
similarity onto the truth (`aligned`: the error of the cams relative to each other, which is what
depth sees).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..io import Camera, read_cam, read_pfm
from .pose_refine import gauge, moved_pose


def rotation(axis: np.ndarray, deg: float) -> np.ndarray:
    """[3,3] rotation by ``deg`` degrees about ``axis`` (Rodrigues)."""
    a = axis / np.linalg.norm(axis)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    t = np.radians(deg)
    return np.eye(3) + np.sin(t) * k + (1 - np.cos(t)) * k @ k


def perturbed(c: Camera, rng: np.random.Generator, deg: float, rel: float) -> Camera:
    """``c`` turned by ``deg`` about a random axis and its centre moved ``rel`` x its mean depth in a
    random direction (the rng draws the axis, then the move)."""
    R = rotation(rng.normal(size=3), deg) @ c.R
    centre = c.center + rng.normal(size=3) / np.sqrt(3) * rel * np.mean(c.depth_range())
    E = np.eye(4)
    E[:3, :3], E[:3, 3] = R, -R @ centre
    return Camera(E, c.K, c.depth_min, c.depth_interval, c.depth_num, c.depth_max)


def aligned(cams: list[Camera], gt: list[Camera]) -> list[Camera]:
    """``cams`` moved by the similarity that best puts them on ``gt`` (pose_refine's gauge fit)."""
    s, R, t = gauge(np.array([c.R for c in cams]), np.array([c.center for c in cams]),
                    np.array([c.R for c in gt]), np.array([c.center for c in gt]))
    out = []
    for c in cams:
        E = np.eye(4)
        E[:3, :3], E[:3, 3] = moved_pose(c.extrinsic, s, R, t)
        out.append(Camera(E, c.K, c.depth_min, c.depth_interval))
    return out


def project_gap(a: Camera, b: Camera, X: np.ndarray) -> np.ndarray:
    """Pixel distances between where cams a and b project world points X [3, P] (both in front)."""
    pa, pb = a.K @ (a.R @ X + a.t[:, None]), b.K @ (b.R @ X + b.t[:, None])
    ok = (pa[2] > 0) & (pb[2] > 0)
    return np.linalg.norm(pa[:2, ok] / pa[2, ok] - pb[:2, ok] / pb[2, ok], axis=0)


def displacement(true: Path, cams: list[Camera], align: bool = False) -> float:
    """Median pixel distance between where the true cams of the rendered scene ``true`` and ``cams``
    (views 0..n-1) project the true surface (300 GT-depth pixels of every view, back-projected)."""
    gt = [read_cam(true / "cams" / f"{v:08d}_cam.txt") for v in range(len(cams))]
    cams = aligned(cams, gt) if align else cams
    rng = np.random.default_rng(0)
    X = []
    for v, c in enumerate(gt):
        d = read_pfm(true / "gt" / "depth" / f"{v:08d}.pfm")
        ys, xs = np.nonzero(d > 0)
        k = rng.choice(len(xs), 300)
        p = np.stack([xs[k], ys[k], np.ones(300)]) * d[ys[k], xs[k]]
        X.append((c.R.T @ (np.linalg.inv(c.K) @ p - c.t[:, None])).T)
    X = np.concatenate(X).T
    return float(np.median(np.concatenate([project_gap(a, b, X) for a, b in zip(gt, cams)])))


def depth_within(ws, true: Path, views: list[int]) -> float:
    """Share of the GT pixels of ``views`` whose depth in workspace ``ws`` is within 1 %."""
    hit = tot = 0
    for v in views:
        d, g = read_pfm(ws.path("depth", f"{v:08d}.pfm")), read_pfm(true / "gt" / "depth" / f"{v:08d}.pfm")
        m = g > 0
        hit += int((np.abs(d[m] - g[m]) < 0.01 * g[m]).sum())
        tot += int(m.sum())
    return hit / max(tot, 1)
