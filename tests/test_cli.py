"""The CLI as a user meets it: start-up cost, option checks that need no work done."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
from click.testing import CliRunner

from gomvs_cli.main import cli

HEAVY = ("torch", "cv2", "open3d", "pycolmap", "scipy", "matplotlib")

# Runs the CLI in a fresh interpreter and reports which heavy modules really loaded (a module made
# by pipelines.lazy that was never touched is not loaded).
_PROBE = """
import json, sys
from gomvs_cli.main import cli
try:
    cli(sys.argv[1:], standalone_mode=False)
finally:
    loaded = [m for m in %r if type(sys.modules.get(m)).__name__ == "module"]
    print("\\nLOADED=" + json.dumps(loaded))
""" % (HEAVY,)


def _probe(*args: str) -> tuple[subprocess.CompletedProcess, list[str]]:
    p = subprocess.run([sys.executable, "-c", _PROBE, *args], capture_output=True, text=True, timeout=120)
    line = [ln for ln in p.stdout.splitlines() if ln.startswith("LOADED=")]
    assert line, p.stdout + p.stderr
    return p, json.loads(line[-1][len("LOADED="):])


@pytest.mark.parametrize("args", [["--help"], ["--version"], ["depth", "--help"], ["normals", "--help"],
                                  ["reconstruct", "--help"], ["synth", "--help"]])
def test_help_loads_no_heavy_module(args):
    p, loaded = _probe(*args)
    assert p.returncode == 0, p.stderr
    assert loaded == [], f"`gomvs {' '.join(args)}` imported {loaded}"


@pytest.fixture(scope="module")
def done_ws(tmp_path_factory):
    """A tiny scene reconstructed once (import path: the synthetic scene has cameras)."""
    from pipelines.synth import render_scene

    root = tmp_path_factory.mktemp("cli")
    scene = render_scene(root / "scene", kind="object", views=4, size=(96, 80), seed=5, points=2000)
    ws = root / "ws"
    r = CliRunner().invoke(cli, ["reconstruct", str(scene), "-w", str(ws), "--max-size", "96x80"])
    assert r.exit_code == 0, r.output
    return scene, ws


def _manifests(ws):
    return {s: (ws / s / "manifest.json").read_bytes() for s in ("sfm", "normals", "depth", "fuse")}


def test_cached_reconstruct_loads_no_torch(done_ws):
    scene, ws = done_ws
    before = _manifests(ws)
    p, loaded = _probe("reconstruct", str(scene), "-w", str(ws), "--max-size", "96x80")
    assert p.returncode == 0, p.stderr
    assert "all cached" in p.stdout + p.stderr
    # cv2 (~0.1 s) is allowed: the report page (WS/report.html) is refreshed after every command.
    assert [m for m in loaded if m != "cv2"] == [], f"a fully cached reconstruct imported {loaded}"
    assert _manifests(ws) == before


def test_reversed_view_range_is_named(tmp_path):
    r = CliRunner().invoke(cli, ["depth", "-w", str(tmp_path / "ws"), "--views", "5-2"])
    assert r.exit_code != 0
    assert "range 5-2 is empty" in r.output and "2-5" in r.output, r.output
    assert not (tmp_path / "ws").exists()


def test_an_unknown_synth_look_is_one_line(tmp_path):
    r = CliRunner().invoke(cli, ["synth", str(tmp_path / "scene"), "--look", "nope", "--views", "3"])
    assert r.exit_code != 0
    lines = [ln for ln in r.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and "look 'nope' is unknown" in lines[0] and "hard-photo" in lines[0], r.output
    assert not (tmp_path / "scene").exists() and list(tmp_path.iterdir()) == []


def test_fp16_on_cpu_is_refused_before_any_work(done_ws):
    _, ws = done_ws
    before = _manifests(ws)
    r = CliRunner().invoke(cli, ["depth", "-w", str(ws), "--precision", "fp16", "--device", "cpu", "--force"])
    assert r.exit_code != 0
    assert "fp16 needs a CUDA device" in r.output, r.output
    assert len([ln for ln in r.output.splitlines() if ln.strip()]) == 1
    assert _manifests(ws) == before


def test_every_workspace_file_respects_the_umask(done_ws):
    """Atomic writes (mkstemp) used to leave cams, pair.txt, PFMs, PNGs and manifests at 0600."""
    from pipelines.io import default_mode

    _, ws = done_ws
    wrong = {}
    for p in ws.rglob("*"):
        if ".staging" in p.parts or p.is_symlink():
            continue
        want = default_mode(directory=p.is_dir())
        if (p.stat().st_mode & 0o777) != want:
            wrong[str(p.relative_to(ws))] = oct(p.stat().st_mode & 0o777)
    assert not wrong, f"not {oct(default_mode())}: {dict(list(wrong.items())[:8])}"


@pytest.mark.parametrize("umask", [0o022, 0o027, 0o002])
def test_atomic_writes_follow_any_umask(tmp_path, umask):
    code = f"""
import os; os.umask({umask})
import numpy as np
from pipelines import io
io.write_pfm('{tmp_path}/d.pfm', np.ones((2, 3), np.float32))
io.atomic_write_bytes('{tmp_path}/m.json', b'{{}}')
from pipelines.synth import render_scene
render_scene('{tmp_path}/scene', kind='object', views=2, size=(32, 24), seed=0, points=10)
"""
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)
    for name in ("d.pfm", "m.json", "scene/pair.txt"):
        assert (tmp_path / name).stat().st_mode & 0o777 == 0o666 & ~umask, name
    assert (tmp_path / "scene").stat().st_mode & 0o777 == 0o777 & ~umask


def test_full_disk_mid_stage_is_one_line_and_keeps_the_results(done_ws, monkeypatch):
    """ENOSPC from a writer (here the 3rd file the depth stage writes) used to end in
    `internal error: OSError: [Errno 28] ...` with no path and no hint."""
    import errno

    from pipelines import io

    _, ws = done_ws
    before = _manifests(ws)
    fused = (ws / "fused.ply").read_bytes()
    opened = []

    class FullFile:  # write() fails as on a full disk: ENOSPC and no file name
        def __init__(self, f):
            self.f = f

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.f.close()

        def __getattr__(self, name):  # flush, fileno, ...
            return getattr(self.f, name)

        def write(self, data):
            if len(opened) >= 3:
                raise OSError(errno.ENOSPC, "No space left on device")
            return self.f.write(data)

    class FullDiskOs:  # pipelines.io.atomic's view of os: its temp files are FullFiles
        def __getattr__(self, name):
            return getattr(os, name)

        def fdopen(self, fd, mode="r"):
            opened.append(fd)
            return FullFile(os.fdopen(fd, mode))

    monkeypatch.setattr(io.atomic, "os", FullDiskOs())
    # --workers 1: the patched `os` exists only in this process, so the views must be written here.
    r = CliRunner().invoke(cli, ["-q", "depth", "-w", str(ws), "--force", "--max-size", "96x80", "--workers", "1"])
    assert r.exit_code == 1, r.output
    lines = [ln for ln in r.output.splitlines() if ln.strip()]
    assert len(lines) == 1, r.output
    assert lines[0].startswith(f"error: cannot write {ws}/.staging/depth-"), lines[0]  # the file, named
    assert "No space left on device" in lines[0] and "kept" in lines[0] and "rerun" in lines[0]
    assert _manifests(ws) == before and (ws / "fused.ply").read_bytes() == fused


def test_plain_progress_lines_when_not_a_terminal(monkeypatch, capsys):
    from pipelines import log

    monkeypatch.setattr(log, "PROGRESS_EVERY", 0.0)
    log.setup()
    assert list(log.track(range(4), "depth (classic)")) == [0, 1, 2, 3]
    with log.status("mapping (incremental)"):
        import time

        time.sleep(0.05)
    err = capsys.readouterr().err
    assert "depth (classic): 2/4 (50 %)" in err and "about" in err, err
    assert "mapping (incremental): still running" in err, err
