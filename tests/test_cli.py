"""The CLI as a user meets it: start-up cost, option checks that need no work done."""

from __future__ import annotations

import json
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
    assert loaded == [], f"a fully cached reconstruct imported {loaded}"
    assert _manifests(ws) == before


def test_reversed_view_range_is_named(tmp_path):
    r = CliRunner().invoke(cli, ["depth", "-w", str(tmp_path / "ws"), "--views", "5-2"])
    assert r.exit_code != 0
    assert "range 5-2 is empty" in r.output and "2-5" in r.output, r.output
    assert not (tmp_path / "ws").exists()


def test_fp16_on_cpu_is_refused_before_any_work(done_ws):
    _, ws = done_ws
    before = _manifests(ws)
    r = CliRunner().invoke(cli, ["depth", "-w", str(ws), "--precision", "fp16", "--device", "cpu", "--force"])
    assert r.exit_code != 0
    assert "fp16 needs a CUDA device" in r.output, r.output
    assert len([ln for ln in r.output.splitlines() if ln.strip()]) == 1
    assert _manifests(ws) == before
