"""Shared fixtures: the ../shared folder (real data, golden vector) and small helpers."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("GOMP_SPINCOUNT", "10000")  # before torch loads: see gomvs_cli/__init__.py

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("GOMVS_SHARED", REPO.parent / "shared"))


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    if not SHARED.is_dir():
        pytest.skip("../shared is absent (real data and golden vector live there)")
    return SHARED


@pytest.fixture(scope="session")
def repo_dir() -> Path:
    return REPO


@pytest.fixture(scope="session")
def golden_inprocess(shared_dir):
    """Our network fed the golden inputs directly (fp32, CPU): (outputs, golden outputs.npz, args).

    Session-scoped: the network conformance test and the CLI conformance test both compare with it,
    and one forward pass at 320x256 costs tens of seconds on a loaded 2-core machine."""
    import numpy as np
    import torch

    from pipelines.depth.gomvs_net import load_gomvs

    g = shared_dir / "reference" / "golden"
    inp, out = np.load(g / "inputs.npz"), np.load(g / "outputs.npz")
    proj = {f"stage{s}": torch.from_numpy(inp[f"proj_stage{s}"])[None] for s in (1, 2, 3)}
    args = (torch.from_numpy(inp["imgs"])[None], proj, torch.from_numpy(inp["depth_values"])[None],
            torch.from_numpy(inp["normal"])[None])
    model = load_gomvs(g / "gomvs_random.ckpt")  # strict=True inside
    with torch.inference_mode():
        res = model(*args)
    return res, out, args


@pytest.fixture(scope="session")
def mesh_chain(tmp_path_factory):
    """A tiny real chain shared by the mesh and report tests: a synthetic object scene (6 views,
    192x160) through `gomvs reconstruct --mesh`. Returns (scene folder, workspace)."""
    from click.testing import CliRunner

    from gomvs_cli.main import cli
    from pipelines.synth import render_scene

    root = tmp_path_factory.mktemp("mesh_chain")
    scene = render_scene(root / "scene", kind="object", views=6, size=(192, 160), seed=5, points=20_000)
    ws = root / "ws"
    r = CliRunner().invoke(cli, ["reconstruct", str(scene), "-w", str(ws), "--max-size", "192x160", "--mesh"])
    assert r.exit_code == 0, r.output
    return scene, ws
