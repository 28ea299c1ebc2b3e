"""The cache: keys, atomic commit, skip on match, untouched workspace on failure, per-view resume."""

import json
import os
from pathlib import Path

import pytest

from pipelines.workspace import Workspace, stage_key


def _run_depth(ws, opts, views, fail_at=None):
    run = ws.begin("depth", opts, {"sfm": "abc"})
    if run is None:
        return None
    for v in run.pending(views, lambda v: [f"depth/{v}.pfm"]):
        if v == fail_at:
            raise RuntimeError("boom")
        run.out("depth", f"{v}.pfm").write_text(json.dumps(opts))
    return run.commit({"views": len(views)}).manifest


def test_key_depends_on_everything():
    base = stage_key("depth", {"a": 1}, {"sfm": "k"})
    assert base == stage_key("depth", {"a": 1}, {"sfm": "k"})
    assert base != stage_key("depth", {"a": 2}, {"sfm": "k"})
    assert base != stage_key("depth", {"a": 1}, {"sfm": "k2"})
    assert base != stage_key("fuse", {"a": 1}, {"sfm": "k"})


def test_commit_skip_and_rerun(tmp_path):
    ws = Workspace(tmp_path / "ws")
    m = _run_depth(ws, {"x": 1}, [0, 1, 2])
    assert m["views"] == 3 and ws.key("depth") == m["key"]
    assert (ws.path("depth", "2.pfm")).exists() and not list((ws.root / ".staging").glob("depth-*"))
    assert _run_depth(ws, {"x": 1}, [0, 1, 2]) is None  # cache hit
    m2 = _run_depth(ws, {"x": 2}, [0, 1, 2])  # changed option reruns
    assert m2["key"] != m["key"] and json.loads(ws.path("depth", "0.pfm").read_text()) == {"x": 2}


def test_failure_leaves_workspace_and_resumes(tmp_path):
    ws = Workspace(tmp_path / "ws")
    first = _run_depth(ws, {"x": 1}, [0, 1, 2])
    with pytest.raises(RuntimeError):
        _run_depth(ws, {"x": 2}, [0, 1, 2], fail_at=2)
    # The finished result of the earlier run is untouched.
    assert ws.key("depth") == first["key"]
    assert json.loads(ws.path("depth", "0.pfm").read_text()) == {"x": 1}
    # Rerunning the same options resumes: views 0 and 1 are kept from staging.
    m = _run_depth(ws, {"x": 2}, [0, 1, 2])
    assert m["resumed_views"] == 2
    assert json.loads(ws.path("depth", "2.pfm").read_text()) == {"x": 2}


def test_force_and_missing_outputs_rerun(tmp_path):
    ws = Workspace(tmp_path / "ws")
    _run_depth(ws, {"x": 1}, [0])
    assert ws.begin("depth", {"x": 1}, {"sfm": "abc"}, force=True) is not None
    import shutil

    shutil.rmtree(ws.path("depth"))
    assert ws.begin("depth", {"x": 1}, {"sfm": "abc"}) is not None  # an output is gone: not a hit


def test_write_probe_leaves_nothing_even_if_killed_midway(tmp_path, monkeypatch):
    """The writability probe has no name, so dying inside it (here: before any unlink) leaves no file."""
    ws = Workspace(tmp_path / "ws")

    def die(*a, **k):
        raise SystemExit("killed")

    monkeypatch.setattr(os, "unlink", die)
    monkeypatch.setattr(Path, "unlink", die)
    ws.ensure_writable()
    assert list((tmp_path / "ws").iterdir()) == []


def test_unwritable_workspace(tmp_path):
    from pipelines.errors import GomvsError

    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(GomvsError, match="not writable"):
        Workspace(f / "ws").ensure_writable()
