"""SfM when things go wrong (issue #13, cases 7, 8, 9, 13, 14): kill -9, Ctrl-C, a full disk,
two photos that overlap but cannot start a model, piped output, EXIF-rotated photos. Real
processes and signals: `gomvs sfm` runs as a child of the test."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from helpers import wait_until

from pipelines import io

CLI = [sys.executable, "-m", "gomvs_cli.main"]


@pytest.fixture(scope="module")
def photos(tmp_path_factory):
    from pipelines.synth import render_scene

    root = tmp_path_factory.mktemp("sfm_faults")
    scene = render_scene(root / "scene", kind="object", views=8, size=(320, 240), seed=1, points=100)
    return scene / "images"


def _children(pid: int) -> list[int]:
    try:
        kids = Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
    except OSError:
        return []
    return [int(k) for k in kids
            if "spawn_main" in Path(f"/proc/{k}/cmdline").read_bytes().decode(errors="replace")
            and "resource_tracker" not in Path(f"/proc/{k}/cmdline").read_bytes().decode(errors="replace")]


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state not in ("Z", "X")


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_kill_9_takes_the_colmap_child_with_it(photos, tmp_path):
    p = subprocess.Popen([*CLI, "sfm", str(photos), "-w", str(tmp_path / "ws"), "--threads", "1"],
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    kids = None
    try:
        kids = wait_until(lambda: _children(p.pid), 60)
        assert kids, "no COLMAP child appeared"
        # Its log parts appear once the child runs its job (after its start-up, which arms the
        # parent-death signal; a parent killed before that is noticed by the child's own check).
        assert wait_until(lambda: list((tmp_path / "ws").glob(".staging/sfm-*/sfm/colmap.log.part*")), 60)
        # Stopped, the child cannot finish its step and exit by itself: only the kernel's
        # parent-death signal can end it now (an orphan would stay, stopped, for ever).
        for k in kids:
            os.kill(k, signal.SIGSTOP)
        os.kill(p.pid, signal.SIGKILL)
        p.wait()
        t0 = time.monotonic()
        gone = wait_until(lambda: not any(_alive(k) for k in kids), 10)
        assert gone, f"COLMAP child {kids} still there {time.monotonic() - t0:.1f} s after its parent died"
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(p.pid, signal.SIGKILL)
        for k in kids or []:
            with contextlib.suppress(ProcessLookupError):
                os.kill(k, signal.SIGKILL)


def test_ctrl_c_then_rerun_resumes_the_finished_steps(photos, tmp_path):
    ws = tmp_path / "ws"
    p = subprocess.Popen([*CLI, "sfm", str(photos), "-w", str(ws), "--threads", "1"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)

    def features_done():
        return any("features" in q.read_text() for q in ws.glob(".staging/sfm-*/sfm/progress.json"))

    try:
        assert wait_until(features_done, 120, 0.01), "features never finished"
        os.killpg(p.pid, signal.SIGINT)  # what Ctrl-C does: the whole foreground group
        out, err = p.communicate(timeout=60)
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(p.pid, signal.SIGKILL)
    if p.returncode == 0:
        pytest.skip("SfM finished before the interrupt landed (machine too fast for this timing)")
    assert p.returncode == 130, err
    assert "rerun the same command to resume" in err and "Traceback" not in err, err
    assert not (ws / "sfm" / "manifest.json").exists()

    r = subprocess.run([*CLI, "sfm", str(photos), "-w", str(ws), "--threads", "1"], capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    m = json.loads((ws / "sfm" / "manifest.json").read_text())
    assert "features" in m["reused_steps"], m["reused_steps"]
    assert m["registered"] == 8


def test_two_overlapping_photos_one_line_naming_the_log(repo_dir, tmp_path):
    src = sorted((repo_dir / "examples" / "temple" / "images").glob("*.png"))[:2]
    photos = tmp_path / "two"
    photos.mkdir()
    for s in src:
        shutil.copy(s, photos)
    r = subprocess.run([*CLI, "sfm", str(photos), "-w", str(tmp_path / "ws"), "--threads", "1"],
                       capture_output=True, text=True, timeout=300)
    if r.returncode == 0:
        pytest.skip("COLMAP registered the two photos")  # then there is nothing to word
    lines = [ln for ln in r.stderr.splitlines() if ln.strip() and "still running" not in ln]
    assert len(lines) == 1, r.stderr  # no glog "E2026..." lines from the COLMAP child
    assert lines[0].startswith("error: ") and "different scenes" not in lines[0], lines[0]
    log = Path(lines[0].split("COLMAP's log: ")[1].rstrip(")"))
    assert log.is_file() and "incremental_pipeline" in log.read_text()


def _tiny_disk(path: Path, size_kb: int):
    path.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size_kb}k", "tmpfs", str(path)],
                       capture_output=True)
    if r.returncode != 0:
        pytest.skip("cannot mount a small tmpfs here (needs root) to fill a disk")


def test_full_disk_during_sfm_is_one_line(photos, tmp_path):
    disk = tmp_path / "disk"
    _tiny_disk(disk, 96)
    try:
        r = subprocess.run([*CLI, "sfm", str(photos), "-w", str(disk / "ws"), "--threads", "1"],
                           capture_output=True, text=True, timeout=300)
    finally:
        subprocess.run(["umount", "-l", str(disk)], check=False)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip() and "still running" not in ln]
    assert r.returncode == 1, r.stderr
    assert len(lines) == 1 and lines[0].startswith("error: "), r.stderr  # no traceback from the child
    assert "the disk is full" in lines[0] and "rerun" in lines[0], lines[0]
    assert "internal error" not in lines[0]


def test_exif_rotated_photo_is_used_upright_and_piped_output_shows_progress(photos, tmp_path):
    """A photo stored as turned pixels + orientation tag 6 (rotate 90 degrees clockwise to view).
    The same run, with stderr piped, checks the periodic progress lines (case 13)."""
    from PIL import Image

    rotated = tmp_path / "photos"
    rotated.mkdir()
    names = sorted(p.name for p in photos.glob("*.png"))
    upright = {n: io.read_image(photos / n) for n in names}
    for n in names:
        stem = Path(n).stem
        if n == names[3]:
            stored = np.ascontiguousarray(np.rot90(upright[n], k=1))  # what the sensor wrote: turned left
            exif = Image.Exif()
            exif[0x0112] = 6
            Image.fromarray(stored).save(rotated / f"{stem}.jpg", quality=97, exif=exif.tobytes())
        else:
            Image.fromarray(upright[n]).save(rotated / f"{stem}.jpg", quality=97)
    before = {p.name: p.read_bytes() for p in rotated.iterdir()}
    tagged = io.read_image(rotated / f"{Path(names[3]).stem}.jpg")
    assert tagged.shape == upright[names[3]].shape  # the reader applies the tag, as viewers do

    ws = tmp_path / "ws"
    env = {**os.environ, "GOMVS_PROGRESS_SECONDS": "0.5"}
    r = subprocess.run([*CLI, "sfm", str(rotated), "-w", str(ws), "--threads", "1"], capture_output=True,
                       text=True, timeout=300, env=env)
    assert r.returncode == 0, r.stderr
    beats = [ln for ln in r.stderr.splitlines() if "still running" in ln or "%)" in ln]
    assert any("SIFT" in ln for ln in beats), r.stderr  # a line while COLMAP extracts
    assert "\x1b[" not in r.stderr  # plain lines, no progress-bar escapes
    assert {p.name: p.read_bytes() for p in rotated.iterdir()} == before  # the photos are untouched
    m = json.loads((ws / "sfm" / "manifest.json").read_text())
    assert m["registered"] == 8, m  # sideways, this view would not register with the same camera
    names_ws = json.loads((ws / "sfm" / "names.json").read_text())
    view = next(int(k) for k, v in names_ws.items() if v == f"{Path(names[3]).stem}.jpg")
    img = io.read_image(next((ws / "images").glob(f"{view:08d}.*")))
    h, w = upright[names[3]].shape[:2]
    assert abs(img.shape[0] - h) <= 2 and abs(img.shape[1] - w) <= 2, img.shape  # landscape, like the others
    h, w = min(h, img.shape[0]), min(w, img.shape[1])
    diff = np.abs(img[:h, :w].astype(float) - upright[names[3]][:h, :w].astype(float)).mean()
    assert diff < 12, diff  # upright pixels (undistortion + JPEG differ slightly), not rotated ones
    assert not (ws / "sfm" / "upright").exists()
