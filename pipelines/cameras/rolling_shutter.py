"""Undo a rolling shutter's rotation in video frames whose poses are known (`--rolling-shutter READOUT`).

A rolling shutter reads the rows one after another, so on a turning camera row y sees the world from
the pose at time t_y = readout * (y / H - 1/2), in units of the step between consecutive frames,
not from the frame's recorded (middle-row) pose. On the HoloLens video (3-11 deg of turn per frame,
4-10 cm of travel) the turn dominates: +-readout/2 of a frame's turn is 1-3 px at the rows' ends,
as large as the parallax depth is read from. The travel within a readout is well under a pixel
there, so only the rotation is undone: per frame the angular velocity comes from the neighbouring
frames' poses (central difference), and each output pixel takes the raw pixel that its row's
rotated camera saw. The result is the global-shutter frame at the recorded pose, which is what the
depth stage assumes.

Conventions: extrinsics are world->camera (DESIGN.md); a frame's rotation at time t (frame steps
from its middle row) is exp([w] t) R_v, w in the camera frame (rad per frame step); images are
[H, W] or [H, W, C] arrays; K is 3x3 at the image's resolution.
"""

from __future__ import annotations

import numpy as np

from .. import log
from ..errors import GomvsError

MAX_STEP_DEG = 30.0
"""Largest turn between consecutive frames that is taken for a video; more means the views are not
frames of one video in recording order (a photo set, or frames out of order)."""


def _rotvec(R: np.ndarray) -> np.ndarray:
    import cv2

    rv, _ = cv2.Rodrigues(np.ascontiguousarray(R, np.float64))
    return rv.ravel()


def angular_velocities(extrinsics: list[np.ndarray], where: str = "the frames") -> np.ndarray:
    """[N, 3] rotation vector per frame step of each frame, in its camera frame (mean of the steps
    to its neighbours). Raises GomvsError for fewer than 2 frames or a step over MAX_STEP_DEG."""
    n = len(extrinsics)
    if n < 2:
        raise GomvsError(f"{where}: --rolling-shutter needs the frames of a video (at least 2, in recording "
                         f"order) to read the camera's turn from; got {n}")
    R = [np.asarray(E, np.float64)[:3, :3] for E in extrinsics]
    steps = np.array([_rotvec(R[v + 1] @ R[v].T) for v in range(n - 1)])  # [N-1, 3]
    deg = np.degrees(np.linalg.norm(steps, axis=1))
    if deg.max() > MAX_STEP_DEG:
        v = int(deg.argmax())
        raise GomvsError(f"{where}: views {v} and {v + 1} are {deg[v]:.0f} deg apart; --rolling-shutter needs the "
                         f"frames of one video in recording order (view ids = frame order, under "
                         f"{MAX_STEP_DEG:.0f} deg per step); leave it out for photos")
    w = np.empty((n, 3))
    w[0], w[-1] = steps[0], steps[-1]
    w[1:-1] = 0.5 * (steps[:-1] + steps[1:])
    return w


def _rotate(p: np.ndarray, rv: np.ndarray) -> np.ndarray:
    """Rodrigues rotation of columns p [3, M] by per-column rotation vectors rv [3, M]."""
    th = np.linalg.norm(rv, axis=0)
    k = rv / np.where(th > 0, th, 1.0)
    c, s = np.cos(th), np.sin(th)
    return p * c + np.cross(k, p, axis=0) * s + k * np.sum(k * p, axis=0) * (1 - c)


def _remap(img: np.ndarray, xy: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    import cv2

    h, wd = shape
    mx, my = xy[0].reshape(h, wd).astype(np.float32), xy[1].reshape(h, wd).astype(np.float32)
    return cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def _pixels(K: np.ndarray, h: int, wd: int) -> tuple[np.ndarray, np.ndarray]:
    ys, xs = np.mgrid[0:h, 0:wd].astype(np.float64)
    rays = np.linalg.inv(K) @ np.stack([xs.ravel(), ys.ravel(), np.ones(h * wd)])
    return rays, ys.ravel()


def unshear(img: np.ndarray, K: np.ndarray, w: np.ndarray, readout: float) -> np.ndarray:
    """The global-shutter frame at the recorded pose: out(u) = raw(K exp([w] t_y) K^-1 u), t_y from
    the raw row, found by fixed-point steps from the output row (|w t| is a fraction of a degree, so
    three steps settle it far below a pixel). readout 0 gives ``img`` back unchanged."""
    if readout == 0:
        return img
    h, wd = img.shape[:2]
    K = np.asarray(K, np.float64)
    rays, yraw = _pixels(K, h, wd)
    w = np.asarray(w, np.float64).reshape(3, 1)
    for _ in range(3):
        q = K @ _rotate(rays, w * (readout * (yraw / h - 0.5)))
        xraw, yraw = q[0] / q[2], q[1] / q[2]
    return _remap(img, np.stack([xraw, yraw]), (h, wd))


def shear(img: np.ndarray, K: np.ndarray, w: np.ndarray, readout: float) -> np.ndarray:
    """The forward model (tests, synthetic video): the rolling-shutter frame that a camera turning at
    w records of the global-shutter frame ``img``: raw(u) = img(K exp(-[w] t_y) K^-1 u), y = u's row."""
    h, wd = img.shape[:2]
    K = np.asarray(K, np.float64)
    rays, y = _pixels(K, h, wd)
    q = K @ _rotate(rays, -np.asarray(w, np.float64).reshape(3, 1) * (readout * (y / h - 0.5)))
    return _remap(img, np.stack([q[0] / q[2], q[1] / q[2]]), (h, wd))


def largest_shift(K: np.ndarray, w: np.ndarray, readout: float) -> float:
    """Pixels the readout moves a frame's top and bottom rows by (small-angle, at the focal length)."""
    return float(0.5 * readout * np.linalg.norm(w) * K[0, 0])


def check_readout(readout: float | str) -> None:
    if readout == "auto":
        return
    if not isinstance(readout, (int, float)) or not (0 <= readout < 1):
        raise GomvsError(f"--rolling-shutter {readout}: the readout is the top-to-bottom read time in frame steps, "
                         "0 <= READOUT < 1 (0 = global shutter; 0.05-0.3 is typical of phones and headsets), "
                         "or 'auto' to estimate it")


# ----------------------------------------------------------------------------------------- readout estimate
SEARCH = np.round(np.arange(-0.2, 0.62, 0.02), 2)
"""Readouts tried by :func:`estimate_readout` (frame steps); below 0 only to see the minimum's far side."""


BLOCKS, BLOCK = 12, 3
"""The estimate reads at most BLOCKS runs of BLOCK consecutive frames, spread over the video."""


def _blocks(n: int) -> list[list[int]]:
    if n <= BLOCKS * BLOCK:
        return [list(range(n))]
    starts = np.linspace(0, n - BLOCK, BLOCKS).round().astype(int)
    return [list(range(s, s + BLOCK)) for s in starts]


def _matches(frames: dict[int, np.ndarray], blocks: list[list[int]], gap: int = 2):
    """SIFT matches (ratio test) between each frame and the ``gap`` frames after it in its block:
    (a, b, ua [M, 2], ub [M, 2]) in pixels."""
    import cv2

    sift = cv2.SIFT_create(nfeatures=3000)
    feats = {v: sift.detectAndCompute(g, None) for v, g in frames.items()}
    bf = cv2.BFMatcher(cv2.NORM_L2)
    out = []
    for block in blocks:
        for i, a in enumerate(block):
            for b in block[i + 1: i + 1 + gap]:
                (ka, da), (kb, db) = feats[a], feats[b]
                if da is None or db is None or len(da) < 2 or len(db) < 2:
                    continue
                good = [m[0] for m in bf.knnMatch(da, db, k=2)
                        if len(m) == 2 and m[0].distance < 0.75 * m[1].distance]
                if good:
                    out.append((a, b, np.array([ka[m.queryIdx].pt for m in good]),
                                np.array([kb[m.trainIdx].pt for m in good])))
    return out


def epipolar_error(matches, Ks, extrinsics, turn, heights, readout: float, trim: float = 0.8) -> float:
    """Trimmed mean (the best ``trim`` share) of the matches' distance from coplanarity with the
    baseline, in pixels at the focal length, when each point is seen through its row's rotation."""
    errs = []
    for a, b, ua, ub in matches:
        d, c = [], []
        for v, u in ((a, ua), (b, ub)):
            E, K = np.asarray(extrinsics[v], np.float64), np.asarray(Ks[v], np.float64)
            rays = np.linalg.inv(K) @ np.vstack([u.T, np.ones(len(u))])
            t = readout * (u[:, 1] / heights[v] - 0.5)  # world direction: R_v^T exp(-[w] t) K^-1 u
            d.append(E[:3, :3].T @ _rotate(rays, -np.asarray(turn[v]).reshape(3, 1) * t))
            c.append(-E[:3, :3].T @ E[:3, 3])
        base = c[1] - c[0]
        base = base / np.linalg.norm(base)
        sin = np.abs(np.cross(d[0].T, d[1].T) @ base) / (np.linalg.norm(d[0], axis=0) * np.linalg.norm(d[1], axis=0))
        errs.append(sin * Ks[a][0, 0])
    e = np.sort(np.concatenate(errs))
    return float(e[: max(1, int(trim * len(e)))].mean())


def estimate_readout(frame, extrinsics: list[np.ndarray], where: str = "the frames") -> dict:
    """The readout that best reconciles the frames' own feature matches with their poses: the
    matches must be coplanar with the baseline once each point is seen through its row's pose. The
    turn within a readout moves points off that plane, so the epipolar error is smallest at the
    true readout (on the HoloLens video: 0.27 px at 0, 0.22 px at 0.10, 0.30 px at 0.25).

    frame(n) -> (gray [H, W] uint8, K 3x3) of the n-th frame in recording order (only the frames of
    :func:`_blocks` are read); returns {"readout", "epipolar_px" (at 0 and at the estimate),
    "matches"}. Raises GomvsError when the camera does not travel or too little matches."""
    turn = angular_velocities(extrinsics, where)
    blocks = _blocks(len(extrinsics))
    read = {v: frame(v) for block in blocks for v in block}
    Ks = {v: np.asarray(k, np.float64) for v, (_, k) in read.items()}
    heights = {v: g.shape[0] for v, (g, _) in read.items()}
    centres = [-np.asarray(E)[:3, :3].T @ np.asarray(E)[:3, 3] for E in extrinsics]
    spread = max(np.linalg.norm(c - centres[0]) for c in centres)
    matches = [m for m in _matches({v: g for v, (g, _) in read.items()}, blocks) if len(m[2]) >= 8
               and np.linalg.norm(centres[m[1]] - centres[m[0]]) > 1e-3 * max(spread, 1e-12)]
    n = sum(len(m[2]) for m in matches)
    if n < 50:
        raise GomvsError(f"{where}: --rolling-shutter auto found {n} feature matches between frames that move "
                         "(it needs the camera to travel and at least 50 matches); give the readout as a number")
    cost = np.array([epipolar_error(matches, Ks, extrinsics, turn, heights, r) for r in SEARCH])
    if cost.argmin() == len(SEARCH) - 1:  # the minimum may lie past the search: clipped, so say so
        log.warn(f"{where}: --rolling-shutter auto found its best readout at the search's end "
                 f"({SEARCH[-1]:.2f} frame steps); the true one may be longer: give it as a number")
    i = int(np.clip(cost.argmin(), 1, len(SEARCH) - 2))
    c0, c1, c2 = cost[i - 1: i + 2]
    curv = c0 - 2 * c1 + c2  # vertex of the parabola through the three readouts around the minimum
    step = SEARCH[1] - SEARCH[0]
    best = SEARCH[i] + (0.5 * step * (c0 - c2) / curv if curv > 0 else 0.0)
    best = float(np.clip(round(best, 3), 0.0, 0.99))
    return {"readout": best, "matches": n, "epipolar_px": [round(float(cost[SEARCH == 0][0]), 4),
            round(epipolar_error(matches, Ks, extrinsics, turn, heights, best), 4)]}
