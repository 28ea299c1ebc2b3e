"""Camera samplers for synthetic scenes: look-at poses that suit MVS for each scene kind.

OpenCV camera frame (x right, y down, z forward), world->camera extrinsics, K at image resolution
with the principal point at the image centre in the integer-pixel convention ((W-1)/2, (H-1)/2).
"""

from __future__ import annotations

import numpy as np

from ..errors import GomvsError
from ..io import Camera
from .geometry import KINDS, UP, Scene


def look_at(center, target, up=UP, roll: float = 0.0) -> np.ndarray:
    """World->camera 4x4 for an OpenCV camera at ``center`` looking at ``target``."""
    f = np.asarray(target, float) - np.asarray(center, float)
    f /= np.linalg.norm(f)
    x = np.cross(f, up)
    x /= np.linalg.norm(x)
    y = np.cross(f, x)
    c, s = np.cos(roll), np.sin(roll)
    x, y = c * x + s * y, -s * x + c * y
    E = np.eye(4)
    E[:3, :3] = np.stack([x, y, f])
    E[:3, 3] = -E[:3, :3] @ np.asarray(center, float)
    return E


def intrinsics(size: tuple[int, int], fov_deg: float) -> np.ndarray:
    """Pinhole K at image resolution, principal point at the image centre in integer-pixel terms."""
    w, h = size
    f = (w / 2) / np.tan(np.radians(fov_deg) / 2)
    return np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]])


PATHS = ("orbit", "forward")


def sample_cameras(scene: Scene, views: int, size: tuple[int, int], seed: int = 0,
                   path: str = "orbit") -> list[Camera]:
    """Look-at cameras for ``scene``: a ring/hemisphere around an object, a walk along a street
    (looking at the facades), an inward ring inside a room. One K for all views (horizontal FOV
    50-65 deg). Neighbouring views are ~10-25 deg apart (object/room) or ~0.5-1 unit (street):
    baselines that suit MVS. Depth-range fields are left 0; ``render_scene`` fills them from GT.

    ``path="forward"`` is a hand-held video instead (:func:`forward_path`): the camera walks
    towards the scene with a short baseline, the case where SfM's scale and focal length are
    least constrained; ``"forward:turn=30,pan=10,..."`` varies it (:func:`parse_path`)."""
    if views < 1:
        raise GomvsError(f"need at least 1 view, got {views}")
    path, opts = parse_path(path)
    rng = np.random.default_rng([int(seed), 7919, KINDS.index(scene.kind)])
    K = intrinsics(size, rng.uniform(50, 65))
    if path == "forward":
        return forward_path(scene, views, K, rng, opts)
    poses = []
    if scene.kind == "object":
        hx, hy = scene.hint["half"]
        dist = max(hx, hy) * rng.uniform(1.6, 2.1)  # the table fills most of the frame
        step = np.radians(rng.uniform(12, 22))
        arc = min(2 * np.pi, step * views)
        start = rng.uniform(0, 2 * np.pi)
        el0 = rng.uniform(25, 45)
        for i in range(views):
            az = start + arc * i / (views if arc >= 2 * np.pi else max(views - 1, 1)) + rng.normal(0, 0.03)
            el = np.radians(np.clip(el0 + rng.normal(0, 6), 15, 65))
            d = dist * rng.uniform(0.92, 1.08)
            C = d * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
            target = np.array([0, 0, scene.hint["top"] * 0.3]) + rng.normal(0, 0.25, 3)
            poses.append(look_at(C, target, roll=rng.normal(0, 0.03)))
    elif scene.kind == "street":
        L = scene.hint["length"]
        step = min(rng.uniform(0.5, 0.9), 0.6 * L / max(views - 1, 1))
        x0 = rng.uniform(-0.1, 0.1) * L - step * (views - 1) / 2
        yaw0, y = rng.uniform(-20, 20), rng.uniform(-5.0, -3.0)
        for i in range(views):
            C = np.array([x0 + i * step + rng.normal(0, 0.05), y + rng.normal(0, 0.1), rng.uniform(1.4, 2.0)])
            yaw = np.radians(yaw0 + rng.normal(0, 6))
            pitch = np.radians(rng.uniform(-8, 6))
            f = np.array([np.sin(yaw) * np.cos(pitch), np.cos(yaw) * np.cos(pitch), np.sin(pitch)])
            poses.append(look_at(C, C + f, roll=rng.normal(0, 0.02)))
    else:
        W, D, H = scene.hint["size"]
        a, bb = 0.3 * W, 0.3 * D
        step = np.radians(rng.uniform(12, 22))
        arc = min(2 * np.pi, step * views)
        start = rng.uniform(0, 2 * np.pi)
        for i in range(views):
            az = start + arc * i / (views if arc >= 2 * np.pi else max(views - 1, 1)) + rng.normal(0, 0.03)
            C = np.array([a * np.cos(az), bb * np.sin(az), rng.uniform(1.4, min(1.9, H - 0.6))])
            # look across the room, past the centre: walls and furniture on the far side fill the view
            across = -C[:2] * rng.uniform(0.3, 1.0) + rng.normal(0, 0.4, 2)
            target = np.array([across[0], across[1], rng.uniform(0.7, 1.4)])
            poses.append(look_at(C, target, roll=rng.normal(0, 0.02)))
    return [Camera(E, K.copy(), 0.0, 0.0) for E in poses]


FORWARD_KEYS = {"travel": (0.01, 0.8), "turn": (-120.0, 120.0), "pan": (0.0, 60.0), "dist": (0.5, 3.0)}


def parse_path(path: str) -> tuple[str, dict[str, float]]:
    """``"orbit"``, ``"forward"`` or ``"forward:key=value,..."`` -> (name, options). Options of a
    forward walk (each overrides one random draw; ranges in FORWARD_KEYS): ``travel`` the share of
    the distance to the scene walked over the sequence (the speed), ``turn`` the degrees the walk
    curves by (still looking at the scene: an arc), ``pan`` the degrees the gaze sweeps across the
    scene while walking (rotation), ``dist`` a factor on the starting distance (scene depth)."""
    name, _, spec = str(path).partition(":")
    if name not in PATHS or (spec and name != "forward"):
        raise GomvsError(f"camera path '{path}': use orbit, forward or forward:key=value,... "
                         f"(keys {', '.join(FORWARD_KEYS)})")
    opts: dict[str, float] = {}
    for item in filter(None, spec.split(",")):
        key, _, value = item.partition("=")
        lo, hi = FORWARD_KEYS.get(key.strip(), (None, None))
        try:
            v = float(value)
        except ValueError:
            v = None
        if lo is None or v is None or not lo <= v <= hi:
            raise GomvsError(f"camera path '{path}': '{item}' is not one of "
                             + ", ".join(f"{k}={a:g}..{b:g}" for k, (a, b) in FORWARD_KEYS.items()))
        opts[key.strip()] = v
    return name, opts


def _about_up(v: np.ndarray, a: float) -> np.ndarray:
    """``v`` rotated by ``a`` radians about UP."""
    par = UP * (v @ UP)
    perp = v - par
    return par + np.cos(a) * perp + np.sin(a) * np.cross(UP, perp)


def forward_path(scene: Scene, views: int, K: np.ndarray, rng: np.random.Generator,
                 opts: dict[str, float] | None = None) -> list[Camera]:
    """A hand-held video walking towards the scene: the camera advances 15-30 % of its distance to
    what it looks at over the whole sequence, mostly along its viewing direction (a sideways drift
    of up to a third of the advance), with hand jitter (a few mm, ~0.5 deg) and a slowly drifting
    gaze. Frames are consecutive: neighbours are a few mm to cm apart. ``opts`` (:func:`parse_path`)
    change the speed, curve the walk, pan the gaze or move the start; the random draws stay the
    same, so a path without options is the same as before they existed."""
    opts = opts or {}
    far = opts.get("dist", 1.0)
    if scene.kind == "object":
        hx, hy = scene.hint["half"]
        target = np.array([0.0, 0.0, scene.hint["top"] * 0.3])
        dist = max(hx, hy) * rng.uniform(2.0, 2.6) * far
        az, el = rng.uniform(0, 2 * np.pi), np.radians(rng.uniform(20, 40))
        start = target + dist * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    elif scene.kind == "street":
        start = np.array([rng.uniform(-0.2, 0.2) * scene.hint["length"], rng.uniform(-5.0, -3.0) * far, 1.6])
        yaw = np.radians(rng.uniform(-25, 25))
        target = start + np.array([np.sin(yaw), np.cos(yaw), 0.0]) * abs(start[1])
    else:
        W, D, H = scene.hint["size"]
        az = rng.uniform(0, 2 * np.pi)
        start = np.array([0.3 * W * np.cos(az), 0.3 * D * np.sin(az), rng.uniform(1.4, min(1.9, H - 0.6))])
        target = np.array([-start[0] * 0.8, -start[1] * 0.8, rng.uniform(0.7, 1.2)])
        start = target + (start - target) * far
    ahead = target - start
    dist = float(np.linalg.norm(ahead))
    ahead /= dist
    side = np.cross(ahead, UP)
    side /= np.linalg.norm(side)
    travel = dist * rng.uniform(0.15, 0.3)
    travel = dist * opts["travel"] if "travel" in opts else travel
    drift = travel * rng.uniform(-0.33, 0.33)
    t = np.linspace(0.0, 1.0, views)
    jitter = np.cumsum(rng.normal(0, 0.002 * dist, (views, 3)), 0)  # a hand's random walk
    gaze = np.cumsum(rng.normal(0, 0.01 * dist, (views, 3)), 0)
    turn, pan = np.radians(opts.get("turn", 0.0)), np.radians(opts.get("pan", 0.0))
    poses = []
    for i in range(views):
        if turn:  # the heading turns at a constant rate: the walk is a circular arc of length `travel`
            a, par = turn * t[i], UP * (ahead @ UP)  # the climb (or descent) stays linear
            # the arc's chord
            walked = par * t[i] + _about_up(ahead - par, a / 2) * (2 * np.sin(a / 2) / turn)
        else:
            walked = ahead * t[i]
        C = start + walked * travel + side * drift * t[i] + jitter[i]
        look = _about_up(target + gaze[i] - C, pan * (t[i] - 0.5))  # a pan sweeps across the target
        poses.append(look_at(C, C + look, roll=rng.normal(0, 0.01)))
    return [Camera(E, K.copy(), 0.0, 0.0) for E in poses]
