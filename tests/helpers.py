"""Helpers shared by test modules (importable: pytest puts tests/ on sys.path)."""

import hashlib
import shutil
import time
from pathlib import Path

import numpy as np

from pipelines.io import read_cam, read_pfm, read_ply

# Rewritten by every command that succeeds, by design (the run report and its command log).
REPORT_FILES = ("report.html", "history.jsonl")


def ws_digest(ws: Path) -> str:
    """Hash of every file in the workspace outside .staging (what 'untouched' must preserve),
    leaving out the report page and command history that each successful command refreshes."""
    h = hashlib.sha1()
    for p in sorted(Path(ws).rglob("*")):
        if p.is_file() and ".staging" not in p.parts and p.relative_to(ws).as_posix() not in REPORT_FILES:
            h.update(str(p.relative_to(ws)).encode() + p.read_bytes())
    return h.hexdigest()


def forget_file_records(ws: Path, stage: str) -> None:
    """Drop a stage manifest's file records, as in a workspace written before they existed: its
    outputs are then trusted as they stand, so a test can hand-edit them to exercise a reader's own
    checks (with the records, a hand-edited output is reported as damaged before any reader runs)."""
    import json

    p = Path(ws) / stage / "manifest.json"
    m = json.loads(p.read_text())
    m.pop("files", None)
    p.write_text(json.dumps(m))


MANIFEST_FIELDS = ("stage", "key", "options", "upstream", "outputs", "views", "view_keys", "layout")


def outputs_digest(ws: Path) -> str:
    """Hash of what a run produced, independent of when and how it ran: every file's bytes outside
    .staging (logs left out), and of each manifest the fields that describe the result, not the run
    (key, options, upstream, outputs, views, layout; not its times, resume counts or file mtimes);
    the report page and command log are left out (they describe the runs)."""
    import json

    h = hashlib.sha1()
    for p in sorted(Path(ws).rglob("*")):
        if not p.is_file() or ".staging" in p.parts or p.suffix == ".log" or \
                p.relative_to(ws).as_posix() in REPORT_FILES:
            continue
        h.update(str(p.relative_to(ws)).encode())
        if p.name == "manifest.json":
            m = json.loads(p.read_text())
            h.update(json.dumps({k: m.get(k) for k in MANIFEST_FIELDS}, sort_keys=True).encode())
        else:
            h.update(p.read_bytes())
    return h.hexdigest()


def write_colmap_model(scene: Path, out: Path, model: str = "PINHOLE", binary: bool = False, n_points: int = 3000):
    """An ETH3D-like scene from the GT: images/<name>.png + sparse/ (cameras, images, points3D)."""
    import pycolmap

    names = sorted(p.stem for p in (scene / "images").glob("*.png"))
    cams = [read_cam(scene / "cams" / f"{n}_cam.txt") for n in names]
    depths = [read_pfm(scene / "gt" / "depth" / f"{n}.pfm") for n in names]
    (out / "images").mkdir(parents=True)
    for n in names:
        shutil.copy(scene / "images" / f"{n}.png", out / "images" / f"view_{n[-3:]}.png")
    h, w = depths[0].shape
    rec = pycolmap.Reconstruction()
    K = cams[0].K
    cam = pycolmap.Camera.create_from_model_name(1, model, K[0, 0], w, h)
    # COLMAP puts pixel centres at +0.5.
    pinhole = [K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5]
    cam.params = pinhole if model == "PINHOLE" else pinhole + [0.0] * (len(cam.params) - 4)
    rec.add_camera_with_trivial_rig(cam)
    xyz = read_ply(scene / "gt" / "points.ply")["xyz"]
    xyz = xyz[np.random.default_rng(0).choice(len(xyz), n_points, replace=False)]
    obs = []  # per view: (point index, xy)
    for c, d in zip(cams, depths):
        pc = xyz @ c.R.T + c.t
        uv = pc @ c.K.T
        uv = uv[:, :2] / uv[:, 2:3]
        px = np.round(uv).astype(int)
        ok = (pc[:, 2] > 0) & (px[:, 0] >= 0) & (px[:, 0] < w) & (px[:, 1] >= 0) & (px[:, 1] < h)
        idx = np.flatnonzero(ok)
        seen = np.abs(d[px[idx, 1], px[idx, 0]] - pc[idx, 2]) < 0.01 * pc[idx, 2]
        obs.append((idx[seen], uv[idx[seen]] + 0.5))
    for i, (n, c) in enumerate(zip(names, cams)):
        im = pycolmap.Image(name=f"view_{n[-3:]}.png", keypoints=obs[i][1], camera_id=1, image_id=i + 1)
        rec.add_image_with_trivial_frame(im, pycolmap.Rigid3d(c.extrinsic[:3]))
    for p in range(len(xyz)):
        els = [pycolmap.TrackElement(i + 1, int(np.flatnonzero(o == p)[0])) for i, (o, _) in enumerate(obs) if p in o]
        if len(els) >= 2:
            rec.add_point3D(xyz[p], pycolmap.Track(els))
    (out / "sparse").mkdir()
    (rec.write_binary if binary else rec.write_text)(str(out / "sparse"))
    return out


def gomvs_child(argv: list[str], log_path: str) -> None:
    """Run `gomvs ARGV` in this (forked) process with its output in ``log_path``: the target of
    the fault-injection test's children, forked from a server that imported the package once, so
    that each killed run costs its work and not a fresh interpreter's torch import."""
    import os
    import sys

    from gomvs_cli.main import cli

    fd = os.open(log_path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    sys.argv = ["gomvs", *argv]
    cli.main(argv, prog_name="gomvs")


def wait_until(cond, timeout: float, step: float = 0.02):
    """Poll ``cond()`` every ``step`` s until it returns something truthy (returned) or ``timeout`` s pass (None)."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        got = cond()
        if got:
            return got
        time.sleep(step)
    return None
