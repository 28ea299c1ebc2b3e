"""`gomvs import --rolling-shutter READOUT`: frames of a turning rolling-shutter camera come back to
the global-shutter frames at their given poses; the scene folder is only read.

The frames are rendered here, not sheared with the module's own forward model: a camera that only
turns sees a panorama (a smooth random texture over longitude and latitude), and each row of a
rolling-shutter frame is rendered through the rotation its row had when it was read,
R(t_y) = exp([w] t_y) R_v with t_y = readout (y / H - 1/2), w the camera's turn per frame step.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from gomvs_cli.main import cli
from pipelines.cameras import rolling_shutter as rs
from pipelines.io import Camera, read_image, write_cam, write_pair

H, W = 240, 320
K = np.array([[400.0, 0, 159.5], [0, 400.0, 119.5], [0, 0, 1]])
TURN = np.array([0.02, 0.12, 0.01])  # rad per frame step (7 deg, as the HoloLens video turns)
READOUT = 0.2  # rows at the frame's ends read 0.1 frame steps from its middle: 4.9 px of shift


def _panorama(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)  # 0.18 deg per texel, about a pixel of the frames
    tex = cv2.GaussianBlur(rng.uniform(0, 255, (1000, 2000)).astype(np.float32), (0, 0), 1.5)
    return cv2.normalize(tex, None, 0, 255, cv2.NORM_MINMAX)


def _render(tex: np.ndarray, R: np.ndarray, readout: float = 0.0) -> np.ndarray:
    """uint8 frame [H, W] of world->camera rotation R; with a readout, row y through R(t_y)."""
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float64)
    rays = np.linalg.inv(K) @ np.stack([xs.ravel(), ys.ravel(), np.ones(H * W)])
    t = readout * (ys.ravel() / H - 0.5)
    d = np.empty_like(rays)
    for y in range(H):  # world direction of each pixel: R_v^T exp(-[w] t_y) K^-1 u
        cols = slice(y * W, (y + 1) * W)
        Rt, _ = cv2.Rodrigues(TURN * t[y * W])
        d[:, cols] = R.T @ Rt.T @ rays[:, cols]
    lon = np.arctan2(d[0], d[2])
    lat = np.arcsin(d[1] / np.linalg.norm(d, axis=0))
    mx = ((lon / np.pi + 1) * 1000 - 0.5).reshape(H, W).astype(np.float32)
    my = ((lat / np.pi + 0.5) * 1000 - 0.5).reshape(H, W).astype(np.float32)
    return np.clip(np.rint(cv2.remap(tex, mx, my, cv2.INTER_CUBIC)), 0, 255).astype(np.uint8)


def _rotations(n: int) -> list[np.ndarray]:
    step, _ = cv2.Rodrigues(TURN)
    R = [cv2.Rodrigues(np.array([0.1, -0.3, 0.05]))[0]]
    for _ in range(n - 1):
        R.append(step @ R[-1])  # R_{v+1} = exp([w]) R_v: a steady turn, w in the camera frame
    return R


def _scene(root: Path, rotations: list[np.ndarray], readout: float, travel: float = 0.0
           ) -> tuple[Path, list[np.ndarray]]:
    """MVSNet-layout video scene of rolling-shutter frames, the camera travelling ``travel`` per frame
    (the panorama is at infinity: no parallax, but the poses have a baseline); returns it and the
    global-shutter frames at the given poses."""
    tex = _panorama()
    (root / "images").mkdir(parents=True)
    (root / "cams").mkdir()
    gs = []
    for v, R in enumerate(rotations):
        E = np.eye(4)
        E[:3, :3] = R
        E[:3, 3] = -R @ (np.array([1.0, 0.1, 0.4]) * travel * v)
        write_cam(root / "cams" / f"{v:08d}_cam.txt", Camera(E, K, 1.0, 0.01, 192, 2.92))
        cv2.imwrite(str(root / "images" / f"{v:08d}.jpg"), _render(tex, R, readout), [cv2.IMWRITE_JPEG_QUALITY, 98])
        gs.append(_render(tex, R))
    n = len(rotations)
    write_pair(root / "pair.txt", {v: [(s, 1.0) for s in range(n) if s != v] for v in range(n)})
    return root, gs


def _tree(folder: Path) -> str:
    h = hashlib.sha1()
    for p in sorted(folder.rglob("*")):
        h.update(str(p.relative_to(folder)).encode() + (p.read_bytes() if p.is_file() else b"dir"))
    return h.hexdigest()


def _err(a: np.ndarray, b: np.ndarray, margin: int = 12) -> float:
    """Mean absolute grey difference inside the frame (the border replicates what no row saw)."""
    return float(np.abs(a.astype(float) - b.astype(float))[margin:-margin, margin:-margin].mean())


def _rows_shift(a: np.ndarray, b: np.ndarray) -> float:
    """Largest |x shift| (px) between a and b over the top and bottom fifths of the rows."""
    out = []
    for rows in (slice(8, H // 5), slice(H - H // 5, H - 8)):
        (dx, _), _ = cv2.phaseCorrelate(a[rows, 8:-8].astype(np.float64), b[rows, 8:-8].astype(np.float64))
        out.append(abs(dx))
    return max(out)


def gomvs(*args):
    return CliRunner().invoke(cli, [str(a) for a in args])


def test_a_rendered_rolling_shutter_frame_is_unsheared_to_its_global_shutter_render():
    tex, R = _panorama(), _rotations(1)[0]
    raw, gs = _render(tex, R, READOUT), _render(tex, R)
    fixed = rs.unshear(raw, K, TURN, READOUT)
    assert _rows_shift(raw, gs) > 3.5  # the readout moves the end rows by ~4.9 px ...
    assert _rows_shift(fixed, gs) < 0.1  # ... the unsheared frame has them back within 0.1 px (0.02)
    assert _err(raw, gs) > 8 * _err(fixed, gs) and _err(fixed, gs) < 1.5  # grey levels: 15.8 -> 0.85
    assert np.array_equal(rs.unshear(raw, K, TURN, 0.0), raw)  # readout 0: the frame as it was
    # the module's forward model agrees with this test's renderer
    assert _err(rs.shear(gs, K, TURN, READOUT), raw) < 1.5


def test_import_unshears_the_video_into_the_workspace_and_leaves_the_scene_as_it_was(tmp_path):
    scene, gs = _scene(tmp_path / "scene", _rotations(4), READOUT)
    before = _tree(scene)
    ws = tmp_path / "ws"
    r = gomvs("import", scene, "-w", ws, "--rolling-shutter", READOUT)
    assert r.exit_code == 0, r.output
    assert "rolling-shutter readout of 0.2 frame steps" in r.output, r.output
    assert _tree(scene) == before  # byte-identical input
    for v in range(4):
        raw = read_image(scene / "images" / f"{v:08d}.jpg")[..., 0]
        got = read_image(ws / "images" / f"{v:08d}.png")[..., 0]
        assert _rows_shift(raw, gs[v]) > 3.5
        assert _rows_shift(got, gs[v]) < 0.2 and _err(got, gs[v]) < 3.0, v
    m = json.loads((ws / "sfm" / "manifest.json").read_text())
    assert m["options"]["rolling_shutter"] == READOUT and m["rolling_shutter"]["readout"] == READOUT
    assert 4.0 < m["rolling_shutter"]["largest_shift_px"] < 5.5
    key = m["key"]

    stamp = (ws / "sfm" / "manifest.json").stat().st_mtime_ns
    r = gomvs("import", scene, "-w", ws, "--rolling-shutter", READOUT)  # unchanged: cached
    assert r.exit_code == 0 and "cache hit" in r.output, r.output
    assert (ws / "sfm" / "manifest.json").stat().st_mtime_ns == stamp
    r = gomvs("import", scene, "-w", ws, "--rolling-shutter", 0.1)  # changed: reruns, new key
    assert r.exit_code == 0 and "readout of 0.1 " in r.output, r.output
    assert json.loads((ws / "sfm" / "manifest.json").read_text())["key"] != key
    r = gomvs("import", scene, "-w", tmp_path / "ws0", "--rolling-shutter", 0)  # 0: the plain import
    plain = gomvs("import", scene, "-w", tmp_path / "ws1")
    assert r.exit_code == 0 and plain.exit_code == 0, r.output + plain.output
    k0, k1 = (json.loads((tmp_path / w / "sfm" / "manifest.json").read_text())["key"] for w in ("ws0", "ws1"))
    assert k0 == k1 and (tmp_path / "ws0" / "images" / "00000000.jpg").read_bytes() == \
        (scene / "images" / "00000000.jpg").read_bytes()
    assert _tree(scene) == before


@pytest.mark.parametrize("case", ["negative", "one frame", "unordered", "not a number", "auto without travel"])
def test_bad_rolling_shutter_input_is_one_line(tmp_path, case):
    rots = _rotations(3)
    if case == "unordered":  # photos of a set, not frames: 60 deg between neighbours
        rots[1] = cv2.Rodrigues(np.array([0.0, 1.05, 0.0]))[0] @ rots[1]
    scene, _ = _scene(tmp_path / "scene", rots[:1] if case == "one frame" else rots, 0.0)
    before = _tree(scene)
    arg = {"negative": -0.1, "not a number": "fast", "auto without travel": "auto"}.get(case, 0.1)
    r = gomvs("import", scene, "-w", tmp_path / "ws", "--rolling-shutter", arg)
    assert r.exit_code != 0
    lines = [ln for ln in r.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in r.output, r.output
    assert {"negative": "0 <= READOUT < 1", "one frame": "at least 2", "unordered": "recording order",
            "not a number": "or 'auto'", "auto without travel": "give the readout as a number"}[case] \
        in r.output, r.output
    assert _tree(scene) == before and not (tmp_path / "ws" / "sfm" / "manifest.json").exists()


@pytest.mark.parametrize("readout", [0.0, 0.2])
def test_auto_estimates_the_readout_of_a_rendered_video(tmp_path, readout):
    """The panorama is at infinity, so with the right readout every match is one world direction,
    coplanar with any baseline; the estimate is where the matches' epipolar error is least."""
    scene, gs = _scene(tmp_path / "scene", _rotations(6), readout, travel=0.05)
    before = _tree(scene)
    r = gomvs("import", scene, "-w", tmp_path / "ws", "--rolling-shutter", "auto")
    assert r.exit_code == 0, r.output
    m = json.loads((tmp_path / "ws" / "sfm" / "manifest.json").read_text())
    got = m["rolling_shutter"]["readout"]
    assert abs(got - readout) < 0.02, m["rolling_shutter"]
    assert m["options"]["rolling_shutter"] == "auto" and "estimated from the frames" in r.output, r.output
    if readout:
        assert _rows_shift(read_image(tmp_path / "ws" / "images" / "00000002.png")[..., 0], gs[2]) < 0.3
    else:  # a global shutter: the frames are copied byte for byte
        assert (tmp_path / "ws" / "images" / "00000002.jpg").read_bytes() == \
            (scene / "images" / "00000002.jpg").read_bytes()
    assert _tree(scene) == before
