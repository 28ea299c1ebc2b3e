"""Issue #13, cases 2-5: concurrent commands, damaged caches, subset runs, failed runs' staging.

One tiny synthetic scene (6 views, 160x120) is reconstructed once; every test works on a copy.
Concurrency uses real `gomvs` processes (``python -m gomvs_cli.main``), never mocks.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from helpers import outputs_digest, ws_digest

from gomvs_cli.main import cli
from pipelines.io import read_pfm, read_ply, view_name
from pipelines.workspace import Workspace

REPO = Path(__file__).resolve().parents[1]
ARGS = ["--max-size", "160x120"]


def gomvs(*args, **kw):
    return CliRunner().invoke(cli, [str(a) for a in args], **kw)


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """(scene, workspace) after one full `gomvs reconstruct`."""
    from pipelines.synth import render_scene

    root = tmp_path_factory.mktemp("safety")
    scene = render_scene(root / "scene", kind="object", views=6, size=(160, 120), seed=5, points=5000)
    r = gomvs("reconstruct", scene, "-w", root / "ws", *ARGS)
    assert r.exit_code == 0, r.output
    return scene, root / "ws"


@pytest.fixture
def ws(finished, tmp_path):
    """A private copy of the finished workspace (copy2 keeps mtimes: still a full cache hit)."""
    dst = tmp_path / "ws"
    shutil.copytree(finished[1], dst, ignore=shutil.ignore_patterns(".staging"))
    return dst


def ran(result) -> list[str]:
    return [s for s, r in result.items() if r.ran]


def reconstruct(scene, ws, *extra) -> list[str]:
    """The stages `gomvs reconstruct SCENE -w WS --max-size 160x120 [--verify]` runs (in process)."""
    from pipelines import reconstruct as rc
    from pipelines.depth import DepthConf
    from pipelines.fusion import make_conf

    conf = rc.ReconstructConf(depth=DepthConf(max_size=(160, 120)), fuse=make_conf("default", device="auto"))
    return ran(rc.run(Workspace(ws, verify="verify" in extra), scene, conf))


def spawn(*args, env=None) -> subprocess.Popen:
    e = {**os.environ, "PYTHONPATH": str(REPO), **(env or {})}
    return subprocess.Popen([sys.executable, "-m", "gomvs_cli.main", *map(str, args)], env=e,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def ply_is_whole(path: Path) -> bool:
    """The header's vertex count times the record size is exactly the data that follows."""
    data = path.read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    head = data[:end].decode().splitlines()
    n = int(next(ln.split()[2] for ln in head if ln.startswith("element vertex")))
    sizes = {"float": 4, "uchar": 1, "int": 4, "uint": 4, "double": 8, "short": 2, "ushort": 2, "char": 1}
    rec = sum(sizes[ln.split()[1]] for ln in head if ln.startswith("property"))
    return len(data) - end == n * rec


# ------------------------------------------------------------------------------------- case 2: lock
def test_second_command_names_the_holder_then_waits_for_it(ws):
    before = ws_digest(ws)
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys; from pipelines.lock import workspace_lock\n"
         "sys.argv = ['gomvs', 'depth', '-w', sys.argv[1]]\n"
         "with workspace_lock(sys.argv[3], 'depth'):\n    print('held', flush=True); sys.stdin.readline()", str(ws)],
        env={**os.environ, "PYTHONPATH": str(REPO)}, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        second = spawn("fuse", "--force", "-w", ws)
        out, err = second.communicate(timeout=120)
        lines = [ln for ln in err.splitlines() if ln.strip()]
        assert second.returncode == 1 and len(lines) == 1, err
        assert "in use by `gomvs depth -w" in lines[0] and f"pid {holder.pid}" in lines[0]
        assert ws_digest(ws) == before  # nothing was written
        # With GOMVS_LOCK_WAIT the second one queues behind the holder and then runs.
        queued = spawn("fuse", "--force", "-w", ws, env={"GOMVS_LOCK_WAIT": "120"})
        time.sleep(1.0)
        assert queued.poll() is None
        holder.stdin.write("\n")
        holder.stdin.flush()
        holder.wait(timeout=30)
        out, err = queued.communicate(timeout=300)
        assert queued.returncode == 0, err
    finally:
        holder.kill()
    assert ply_is_whole(ws / "fused.ply") and Workspace(ws).damage("fuse") == {}


def test_two_real_depth_and_fuse_runs_never_corrupt(ws):
    for stage in ("depth", "fuse"):
        procs = [spawn(stage, "--force", "-w", ws, *(ARGS if stage == "depth" else [])) for _ in range(2)]
        results = [(p.wait(timeout=600), p.stderr.read()) for p in procs]
        ok = [rc for rc, _ in results if rc == 0]
        assert ok, results
        for rc, err in results:  # each one finished, or stopped with the one lock line
            assert rc == 0 or (rc == 1 and "in use by `gomvs " in err and err.count("\n") == 1), err
        w = Workspace(ws)
        assert w.damage(stage) == {} and w.damage("depth") == {}
        assert w.manifest("depth")["views"] == list(range(6))
    assert ply_is_whole(ws / "fused.ply")
    assert len(read_ply(ws / "fused.ply")["xyz"]) == Workspace(ws).manifest("fuse")["stats"]["points"]


# ------------------------------------------------------------------------------------- case 3: damage
def test_damaged_or_missing_depth_map_is_recomputed_alone(finished, ws):
    scene, _ = finished
    p = ws / "depth" / f"{view_name(3)}.pfm"
    p.write_bytes(p.read_bytes()[:1000])  # truncated
    r = gomvs("fuse", "-w", ws)
    assert r.exit_code == 1 and r.output.count("\n") == 1
    assert "00000003.pfm: changed size" in r.output and "gomvs depth -w" in r.output
    assert reconstruct(scene, ws) == ["depth"]  # view 3 again; fused.ply was made from the same maps
    m = Workspace(ws).manifest("depth")
    assert m["kept_views"] == 5 and m["resumed_views"] == 0
    assert _same_outputs(ws, finished[1])
    p.unlink()  # missing
    (ws / "fused.ply").write_bytes(b"ply\n")  # and a damaged cloud
    assert reconstruct(scene, ws) == ["depth", "fuse"]
    assert _same_outputs(ws, finished[1])


def test_verify_checks_content_behind_an_unchanged_stat(finished, ws):
    scene, _ = finished
    p = ws / "confidence" / f"{view_name(2)}.pfm"
    st = p.stat()
    a = read_pfm(p)
    a[:10] = 0.5
    body = p.read_bytes()
    p.write_bytes(body[: len(body) - a.nbytes] + np.flipud(a).astype("<f4").tobytes())
    os.utime(p, ns=(st.st_atime_ns, st.st_mtime_ns))  # same size, same mtime: the cheap check passes
    assert reconstruct(scene, ws) == []
    assert reconstruct(scene, ws, "verify") == ["depth"]
    assert _same_outputs(ws, finished[1])


def test_copied_workspace_stays_a_cache_hit(finished, tmp_path):
    scene, src = finished
    dst = tmp_path / "copy"
    shutil.copytree(src, dst, copy_function=shutil.copyfile)  # new mtimes, same content
    assert reconstruct(scene, dst) == []
    m = json.loads((dst / "depth" / "manifest.json").read_text())
    rel = f"depth/{view_name(0)}.pfm"
    assert m["files"][rel][1] == (dst / rel).stat().st_mtime_ns  # refreshed: next hit is a stat again


# ------------------------------------------------------------------------------------- case 4: subsets
def test_depth_subset_run_replaces_only_those_views(finished, ws):
    scene, _ = finished
    names = lambda d: sorted(p.name for p in (ws / d).iterdir())  # noqa: E731
    before = {d: names(d) for d in ("depth", "confidence")}
    r = gomvs("depth", "-w", ws, *ARGS, "--views", "1")
    assert r.exit_code == 0 and "cache hit" in r.output, r.output
    assert {d: names(d) for d in before} == before
    old1 = read_pfm(ws / "depth" / f"{view_name(1)}.pfm")
    old0 = (ws / "depth" / f"{view_name(0)}.pfm").read_bytes()
    r = gomvs("depth", "-w", ws, *ARGS, "--views", "1", "--num-views", "3")
    assert r.exit_code == 0, r.output
    assert {d: names(d) for d in before} == before  # every map is still there
    assert (ws / "depth" / f"{view_name(0)}.pfm").read_bytes() == old0
    assert not np.array_equal(read_pfm(ws / "depth" / f"{view_name(1)}.pfm"), old1)
    m = Workspace(ws).manifest("depth")
    assert m["views"] == list(range(6)) and m["key"].startswith("mix-")
    assert sorted(map(sorted, m["view_keys"].values())) == [[0, 2, 3, 4, 5], [1]]
    assert gomvs("fuse", "-w", ws).exit_code == 0  # a mixed depth stage is a new input for fusion
    # The full run puts view 1 back under the default options, recomputing that view only.
    r = gomvs("depth", "-w", ws, *ARGS)
    assert r.exit_code == 0 and "1 views computed" in r.output and "5 kept" in r.output, r.output
    assert reconstruct(scene, ws) == ["fuse"]
    assert _same_outputs(ws, finished[1])


def test_normals_subset_run_adds_to_the_others(ws):
    r = gomvs("normals", "-w", ws, "--from", "depth", "--views", "2")
    assert r.exit_code == 0, r.output
    assert sorted(p.name for p in (ws / "normals").glob("*.npy")) == [f"{view_name(2)}.npy"]
    first = (ws / "normals" / f"{view_name(2)}.npy").read_bytes()
    r = gomvs("normals", "-w", ws, "--from", "depth", "--views", "0,1")
    assert r.exit_code == 0, r.output
    m = Workspace(ws).manifest("normals")
    assert m["views"] == [0, 1, 2] and m["maps"] == 3 and len(m["view_keys"]) == 1
    assert (ws / "normals" / f"{view_name(2)}.npy").read_bytes() == first
    r = gomvs("normals", "-w", ws, "--from", "depth")  # the rest; 0-2 are kept, same key
    assert r.exit_code == 0, r.output
    m = Workspace(ws).manifest("normals")
    assert m["views"] == list(range(6)) and m["kept_views"] == 3
    r = gomvs("normals", "-w", ws, "--from", "depth", "--views", "4", "--max-depth-jump", "0.05")
    assert r.exit_code == 0, r.output
    m = Workspace(ws).manifest("normals")
    assert m["views"] == list(range(6)) and [4] in m["view_keys"].values()
    assert (ws / "normals" / f"{view_name(2)}.npy").read_bytes() == first


# ------------------------------------------------------------------------------------- case 5: staging
def test_failing_run_keeps_another_runs_resumable_views(ws, monkeypatch, tmp_path):
    from pipelines.depth import job as depth_job
    from pipelines.depth import stage as depth_stage

    real, calls = depth_stage.write_result, []

    def interrupted_after_two(run, sample, result):
        if len(calls) == 2:
            raise KeyboardInterrupt
        calls.append(sample["view_id"])
        real(run, sample, result)

    monkeypatch.setattr(depth_job, "write_result", interrupted_after_two)
    # --workers 1: the patched writer exists only in this process, so the views must be written here.
    r = gomvs("depth", "-w", ws, *ARGS, "--num-views", "4", "--workers", "1")
    assert r.exit_code == 130, r.output
    monkeypatch.setattr(depth_job, "write_result", real)
    staged = sorted((ws / ".staging").glob("depth-*"))
    assert len(staged) == 1 and len(list((staged[0] / "depth").glob("*.pfm"))) == 2
    broken = tmp_path / "broken.ckpt"
    broken.write_bytes(b"not a checkpoint")
    r = gomvs("depth", "-w", ws, *ARGS, "--weights", broken)
    assert r.exit_code == 1 and r.output.count("\n") == 1, r.output
    assert len(list((staged[0] / "depth").glob("*.pfm"))) == 2  # the interrupted run's views survive
    r = gomvs("depth", "-w", ws, *ARGS, "--num-views", "4")
    assert r.exit_code == 0 and "2 resumed" in r.output, r.output
    assert not list((ws / ".staging").glob("depth-*"))  # a successful run cleans up


def _same_outputs(a: Path, b: Path) -> bool:
    """Every output file has the same bytes (manifests: the same key, views and outputs)."""
    return outputs_digest(a) == outputs_digest(b)
