"""Issue #13 case 1: nothing a command was given as input is written into, moved or deleted.

COLMAP's project habit puts the photos in ``WS/images``, where the MVSNet images belong; the sfm
stage then writes its images, cams and pair.txt under ``WS/mvs/`` and every reader finds them
through the workspace. An input inside any other output folder is refused before any work.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner
from helpers import ws_digest

from gomvs_cli.main import cli
from pipelines.errors import GomvsError
from pipelines.io import read_ply
from pipelines.workspace import Workspace


def gomvs(*args):
    return CliRunner().invoke(cli, [str(a) for a in args])


def folder_bytes(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def manifest_times(ws: Path) -> dict[str, int]:
    return {s: (ws / s / "manifest.json").stat().st_mtime_ns for s in ("sfm", "normals", "depth", "fuse")}


def test_photos_in_ws_images_stay_untouched(tmp_path):
    """The issue's exact layout: mkdir -p scene/images && cp photos/*.png scene/images/ &&
    gomvs reconstruct scene/images -w scene."""
    from pipelines.synth import render_scene

    src = render_scene(tmp_path / "render", kind="object", views=8, size=(320, 240), seed=2)
    photos = tmp_path / "photos"
    photos.mkdir()
    for i, p in enumerate(sorted((src / "images").glob("*.png"))):
        shutil.copy(p, photos / f"IMG_{i:04d}.png")
    rng = np.random.default_rng(0)  # a photo of something else: SfM does not register it
    cv2.imwrite(str(photos / "IMG_9999.png"), rng.integers(0, 255, (240, 320, 3), dtype=np.uint8))
    scene = tmp_path / "scene"
    (scene / "images").mkdir(parents=True)
    for p in photos.glob("*.png"):
        shutil.copy(p, scene / "images" / p.name)
    before = folder_bytes(scene / "images")

    r = gomvs("reconstruct", scene / "images", "-w", scene, "--max-size", "160x120")
    assert r.exit_code == 0, r.output
    assert folder_bytes(scene / "images") == before  # every photo, the unregistered one too
    ws = Workspace(scene)
    assert ws.images_dir == scene / "mvs" / "images" and ws.cams_dir == scene / "mvs" / "cams"
    assert json.loads((scene / "sfm" / "manifest.json").read_text())["layout"]["pair.txt"] == "mvs/pair.txt"
    assert len(list(ws.images_dir.iterdir())) == 8 and len(read_ply(ws.fused_path)["xyz"]) > 500

    times = manifest_times(scene)
    r = gomvs("reconstruct", scene / "images", "-w", scene, "--max-size", "160x120")
    assert r.exit_code == 0 and manifest_times(scene) == times, r.output  # a cache hit, every stage
    assert folder_bytes(scene / "images") == before


def test_import_of_the_workspace_folder_itself(tmp_path):
    """An MVSNet-layout scene used as its own workspace: its images/, cams/ and pair.txt are input."""
    from pipelines.synth import render_scene

    scene = render_scene(tmp_path / "scene", kind="object", views=5, size=(128, 96), seed=4, points=3000)
    before = {p: p.read_bytes() for p in scene.rglob("*") if p.is_file()}

    def untouched() -> bool:
        return all(p.is_file() and p.read_bytes() == b for p, b in before.items())

    r = gomvs("import", scene, "-w", scene)
    assert r.exit_code == 0 and untouched(), r.output
    assert Workspace(scene).cams_dir == scene / "mvs" / "cams"
    times = (scene / "sfm" / "manifest.json").stat().st_mtime_ns
    r = gomvs("import", scene, "-w", scene)
    assert r.exit_code == 0 and "cache hit" in r.output, r.output  # it finds the scene, not our copy
    r = gomvs("reconstruct", scene, "-w", scene, "--max-size", "128x96")
    assert r.exit_code == 0 and untouched(), r.output
    assert (scene / "sfm" / "manifest.json").stat().st_mtime_ns == times  # imported before: a hit
    assert len(read_ply(scene / "fused.ply")["xyz"]) > 100


def test_input_inside_another_output_is_refused_before_any_work(tmp_path):
    ws = tmp_path / "ws"
    (ws / "depth").mkdir(parents=True)
    cv2.imwrite(str(ws / "depth" / "a.png"), np.zeros((8, 8, 3), np.uint8))
    cv2.imwrite(str(ws / "depth" / "b.png"), np.zeros((8, 8, 3), np.uint8))
    before = ws_digest(ws)
    r = gomvs("sfm", ws / "depth", "-w", ws)
    lines = [ln for ln in r.output.splitlines() if ln.strip()]
    assert r.exit_code == 1 and len(lines) == 1 and "which the depth stage replaces" in lines[0], r.output
    assert ws_digest(ws) == before


@pytest.mark.parametrize("rel, expect", [
    ("images", "mvs"), ("images/sub", "mvs"), ("cams", "mvs"), (".", None), ("photos", None),
    ("mvs/images", "refused"), ("sfm/undistorted", "refused"), ("normals", "refused"),
                                         (".staging", "refused"),
])
def test_plan_layout(tmp_path, rel, expect):
    ws = Workspace(tmp_path / "ws")
    if expect == "refused":
        with pytest.raises(GomvsError, match="move it out of the workspace"):
            ws.plan_layout([ws.root / rel])
    else:
        layout = ws.plan_layout([ws.root / rel])
        assert layout == ({} if expect is None else {"images": "mvs/images", "cams": "mvs/cams",
                                                     "pair.txt": "mvs/pair.txt"})
    assert ws.plan_layout([tmp_path / "elsewhere", tmp_path]) == {}  # inputs that hold the workspace: fine
