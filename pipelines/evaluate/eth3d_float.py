"""ETH3DMultiViewEvaluation's float32 arithmetic, operation by operation.

The official program stores everything in float (Eigen::Matrix4f, pcl::PointXYZ) and compiles with
SSE but without FMA, so each product and each sum is rounded to float32 on its own. On ground truth
lying exactly on voxel planes (a floor at z = 0 after a translation of 1.2) or at a beam's edge, a
point's cell or its relevance to a scan ray depends on the last bit, so these functions repeat the
official operations in the official order (numpy float32 ufuncs round every operation, as SSE does):

- scans to the global frame: pcl::transformPointCloud's SSE kernel, ``x*c0 + (y*c1 + (z*c2 + c3))``
  with c_k the matrix columns;
- reconstruction to a scan frame: ``R^T p + R^T (-t)`` with Eigen's 3-term sums ``a0 + (a1 + a2)``
  (its unrolled reduction splits [0,1,2] into [0] and [1,2]); dot products and squared norms the same;
- spherical coordinates and the 2048 x 1024 azimuth/inclination grid whose cells bound the
  candidate scan points (:func:`grid_box`), including the integer truncations of the C++.

Arrays are float32 [N,3] unless said otherwise.
"""

from __future__ import annotations

import numpy as np

F = np.float32
CELLS_INCLINATION = 1024
CELLS_AZIMUTH = 2 * CELLS_INCLINATION
EXTENT_AZIMUTH = F(2 * np.pi / CELLS_AZIMUTH)  # computed in double, stored as float
EXTENT_INCLINATION = F(np.pi / CELLS_INCLINATION)
PI = F(np.pi)


def sum3(a0: np.ndarray, a1: np.ndarray, a2: np.ndarray) -> np.ndarray:
    """Eigen's unrolled 3-term reduction: a0 + (a1 + a2)."""
    return a0 + (a1 + a2)


def dot3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return sum3(a[..., 0] * b[..., 0], a[..., 1] * b[..., 1], a[..., 2] * b[..., 2])


def sqnorm3(a: np.ndarray) -> np.ndarray:
    return dot3(a, a)


def scan_to_global(q: np.ndarray, T: np.ndarray) -> np.ndarray:
    """pcl::transformPointCloud (float, SSE): [M,3] scanner-frame points -> global frame."""
    q = np.asarray(q, F)
    T = np.asarray(T, F)
    x, y, z = q[:, 0:1], q[:, 1:2], q[:, 2:3]
    return x * T[:3, 0] + (y * T[:3, 1] + (z * T[:3, 2] + T[:3, 3]))


def to_scan_matrix(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(scans_R_global = R^T [3,3], scans_T_global = R^T (-1 * t) [3]) of global_T_mesh, in float32."""
    T = np.asarray(T, F)
    Rt = np.ascontiguousarray(T[:3, :3].T)
    nt = -T[:3, 3]
    return Rt, sum3(Rt[:, 0] * nt[0], Rt[:, 1] * nt[1], Rt[:, 2] * nt[2])


def global_to_scan(p: np.ndarray, T: np.ndarray) -> np.ndarray:
    """ComputeAccuracy's ``scans_R_global * p + scans_T_global`` with scans_R_global = R^T and
    scans_T_global = R^T (-1 * t), in float32."""
    p = np.asarray(p, F)
    Rt, Tt = to_scan_matrix(T)
    return sum3(p[:, 0:1] * Rt[:, 0], p[:, 1:2] * Rt[:, 1], p[:, 2:3] * Rt[:, 2]) + Tt


def spherical(p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(radius, azimuth, inclination) float32 as SphericalPoint: norm, atan2(y, x), acos(z / r).
    The transcendental functions run in double and round once (glibc's float versions are
    correctly rounded in all but rare cases, which only matter on a grid-cell edge)."""
    with np.errstate(invalid="ignore", divide="ignore"):
        r = np.sqrt(sqnorm3(p))
        az = np.arctan2(p[:, 1].astype(np.float64), p[:, 0].astype(np.float64)).astype(F)
        inc = np.arccos(np.clip((p[:, 2] / r).astype(np.float64), -1, 1)).astype(F)
    return r, az, inc


def _cell_azimuth(az: np.ndarray) -> np.ndarray:
    f = az / EXTENT_AZIMUTH
    return np.trunc(f).astype(np.int64) - (f < 0)  # static_cast<int> + (f < 0 ? -1 : 0)


def _cell_inclination(inc: np.ndarray) -> np.ndarray:
    # the C++ assigns the quotient to an int first, so the "< 0" correction never sees a fraction
    i = np.trunc(np.nan_to_num(inc / EXTENT_INCLINATION)).astype(np.int64)
    i = i - (i < 0)
    return np.clip(i, 0, CELLS_INCLINATION - 1)


def grid_cells(az: np.ndarray, inc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(azimuth cell wrapped to [0, 2048), inclination cell) of scan points: SphericalPointGrid::CellIndex."""
    return np.mod(_cell_azimuth(az), CELLS_AZIMUTH), _cell_inclination(inc)


def beam_radius(r: np.ndarray, r0: float, tan_div: np.float32) -> np.ndarray:
    return F(r0) + r * tan_div


def tan_divergence(div_deg: float) -> np.float32:
    """tan(kDegToRadFactor * deg) with kDegToRadFactor = float(M_PI / 180)."""
    return F(np.tan(np.float64(F(np.pi / 180.0) * F(div_deg))))


def grid_box(p: np.ndarray, beam: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """ClassifyPoint's search box of grid cells for points p [N,3] (scan frame) with beam radii [N]:
    (min azimuth cell, max azimuth cell, both unwrapped; min, max inclination cell). A scan point
    outside its cells is never tested, even where the exact beam test would pass."""
    r, az, inc = spherical(p)
    with np.errstate(invalid="ignore", divide="ignore"):
        rh = np.sqrt(p[:, 0] * p[:, 0] + p[:, 1] * p[:, 1])
        all_dirs = beam >= r
        vert = np.where(all_dirs, PI, np.arcsin(np.clip(beam / r, 0, 1).astype(np.float64)).astype(F))
        horiz = np.where(all_dirs | (beam >= rh), PI,
                         np.arcsin(np.clip(beam / rh, 0, 1).astype(np.float64)).astype(F))
    return (_cell_azimuth(az - horiz), _cell_azimuth(az + horiz),
            _cell_inclination(inc - vert), _cell_inclination(inc + vert))


def in_box(cell_az: np.ndarray, cell_inc: np.ndarray, box: tuple, i: np.ndarray) -> np.ndarray:
    """For candidate pairs (point i, scan point with cells cell_az / cell_inc): inside i's box?"""
    a0, a1, c0, c1 = (b[i] for b in box)
    width = a1 - a0
    da = np.mod(cell_az - a0, CELLS_AZIMUTH)
    return (cell_inc >= c0) & (cell_inc <= c1) & ((width >= CELLS_AZIMUTH - 1) | (da <= width))


def grid_index(cell_az: np.ndarray, cell_inc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The scan points sorted by grid cell: (order [M], start [2048*1024 + 1]) so that the points of
    cell k are order[start[k]:start[k+1]] (cell k = azimuth + 2048 * inclination)."""
    key = cell_az + CELLS_AZIMUTH * cell_inc
    order = np.argsort(key, kind="stable")
    start = np.searchsorted(key[order], np.arange(CELLS_AZIMUTH * CELLS_INCLINATION + 1))
    return order, start


def box_candidates(box: tuple, order: np.ndarray, start: np.ndarray,
                   idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every (point, scan point) pair that ClassifyPoint visits for the points ``idx``: all scan
    points in all cells of each point's box. Returns (point index [P], scan point index [P])."""
    a0, a1, c0, c1 = (b[idx] for b in box)
    na = np.minimum(a1 - a0 + 1, CELLS_AZIMUTH)  # a box wider than the circle visits each cell once
    nc = c1 - c0 + 1
    cnt = na * nc
    rep = np.repeat(np.arange(len(idx)), cnt)
    local = np.arange(int(cnt.sum())) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    cell = np.mod(a0[rep] + local % na[rep], CELLS_AZIMUTH) + CELLS_AZIMUTH * (c0[rep] + local // na[rep])
    s, m = start[cell], start[cell + 1] - start[cell]
    keep = m > 0
    rep, s, m = rep[keep], s[keep], m[keep]
    off = np.arange(int(m.sum())) - np.repeat(np.cumsum(m) - m, m)
    return idx[np.repeat(rep, m)], order[np.repeat(s, m) + off]
