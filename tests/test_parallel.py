"""Per-view stages on real worker processes and a real two-node local Ray cluster (pipelines/parallel.py).

Every run is compared byte for byte with the serial run of the training-free method on one tiny
synthetic scene (8 views, 160x120). Workers are killed mid-run (the pool is rebuilt and the result
is the same) and so is the driver (the rerun keeps the finished views and computes the rest).
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from helpers import wait_until

from gomvs_cli.main import cli
from pipelines import parallel
from pipelines.depth import stage as depth_stage
from pipelines.errors import GomvsError
from pipelines.io import write_pfm
from pipelines.normals import stage as normals_stage
from pipelines.parallel import ParallelConf
from pipelines.workspace import Workspace

VIEWS = 8


def outputs(ws: Path, folders=("depth", "confidence")) -> dict[str, bytes]:
    """The data files a stage committed (previews aside), by relative path."""
    return {str(p.relative_to(ws)): p.read_bytes() for f in folders for p in sorted((ws / f).glob("*"))
            if p.suffix in (".pfm", ".npy")}


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """A tiny imported synthetic scene and the serial depth run's files (the reference)."""
    from pipelines.cameras import import_scene
    from pipelines.synth import render_scene

    root = tmp_path_factory.mktemp("par")
    src = render_scene(root / "obj", kind="object", views=VIEWS, size=(160, 120), seed=5, points=2000)
    ws = Workspace(root / "base")
    import_scene.run(ws, import_scene.ImportConf(scene=src))
    normals_stage.run(ws, normals_stage.NormalsConf())  # "coarse": depth derives its own, quietly
    serial = root / "serial"
    shutil.copytree(ws.root, serial)
    depth_stage.run(Workspace(serial), depth_stage.DepthConf())
    return {"base": ws.root, "serial": serial, "reference": outputs(serial)}


def fresh(scene, tmp_path) -> Workspace:
    dst = tmp_path / "ws"
    shutil.copytree(scene["base"], dst)
    return Workspace(dst)


def assert_same(scene, ws: Workspace) -> None:
    got, ref = outputs(ws.root), scene["reference"]
    assert sorted(got) == sorted(ref) and sum(k.startswith("depth/") for k in ref) == VIEWS
    assert [k for k in ref if got[k] != ref[k]] == []  # bit for bit


# ------------------------------------------------------------------------------------ unit
def test_resolve_sizes_workers_and_threads(monkeypatch):
    monkeypatch.setattr(parallel, "cpu_count", lambda: 8)
    monkeypatch.setattr(parallel, "memory_workers", lambda: 64)
    assert parallel.resolve(ParallelConf(workers=1)) == parallel.Plan("serial", 1, None)
    assert parallel.resolve(ParallelConf(workers="auto")) == parallel.Plan("processes", 8, 1)
    assert parallel.resolve(ParallelConf(workers="auto", threads=3)) == parallel.Plan("processes", 2, 3)
    assert parallel.resolve(ParallelConf(workers=4)) == parallel.Plan("processes", 4, 2)
    assert parallel.resolve(ParallelConf(workers=4), n_items=3).workers == 3  # never more than the views
    assert parallel.resolve(ParallelConf(ray="auto", threads=2)) == parallel.Plan("ray", 0, 2)
    for bad in ("0", "many", "-2"):
        with pytest.raises(GomvsError, match="--workers"):
            parallel.parse_workers(bad)


def test_auto_is_the_cli_default_and_bounded_by_memory_and_a_gpu(monkeypatch):
    from gomvs_cli.commands.common import parallel_options

    opts = {p.name: p.default for p in parallel_options(lambda **kw: None).__click_params__}
    assert opts["workers"] == "auto"  # every local core unless asked otherwise
    monkeypatch.setattr(parallel, "cpu_count", lambda: 16)
    meminfo = "MemTotal: 8000000 kB\nMemAvailable: 6400000 kB\n"  # 6,250 MiB free: three 2 GiB workers
    monkeypatch.setattr("builtins.open", lambda *a, **k: __import__("io").StringIO(meminfo))
    assert parallel.memory_workers() == 3
    assert parallel.resolve(ParallelConf(workers="auto")) == parallel.Plan("processes", 3, 1)
    assert parallel.resolve(ParallelConf(workers=5)).workers == 5  # an explicit count is obeyed
    auto = ParallelConf(workers="auto")
    assert parallel.for_device(auto, "cuda").workers == 1 and parallel.for_device(auto, "cpu") == auto
    assert parallel.for_device(ParallelConf(workers=4), "cuda").workers == 4
    assert parallel.for_device(ParallelConf(workers="auto", ray="auto"), "cuda").workers == "auto"


def test_token_check_names_the_node_and_the_fix(tmp_path):
    path, token = parallel.write_token(tmp_path)
    parallel.check_token(path, token, parallel.code_version())  # the driver's own view passes
    with pytest.raises(GomvsError, match="cannot see the workspace.*same path"):
        parallel.check_token(str(tmp_path / "elsewhere" / parallel.TOKEN_NAME), token, parallel.code_version())
    with pytest.raises(GomvsError, match="same gomvs code"):
        parallel.check_token(path, token, "0.0.0-other")
    # Same version string, other sources (a checkout driving workers that import an installed copy)
    with pytest.raises(GomvsError, match="same gomvs code"):
        parallel.check_token(path, token, f"{parallel.__version__}+000000000000")


def test_code_version_follows_the_sources(tmp_path):
    """One changed byte in a copied tree gives another code version; an unchanged copy the same one."""
    src = Path(parallel.__file__).resolve().parent
    shutil.copytree(src, tmp_path / "a" / "pipelines", ignore=shutil.ignore_patterns("__pycache__", "*.so"))
    shutil.copytree(tmp_path / "a", tmp_path / "b")
    geo = tmp_path / "b" / "pipelines" / "geometry.py"
    geo.write_text(geo.read_text() + "\n# changed\n")
    probe = "from pipelines import parallel; print(parallel.code_version())"
    got = {k: subprocess.run([sys.executable, "-c", probe], cwd=tmp_path / k, capture_output=True, text=True,
                             env={**os.environ, "PYTHONPATH": str(tmp_path / k)}, check=True).stdout.strip()
           for k in ("a", "b")}
    assert got["a"] == parallel.code_version()
    assert got["b"] != got["a"] and got["b"].split("+")[0] == got["a"].split("+")[0]


def test_incomplete_view_is_never_committed(scene, tmp_path):
    """A view whose PFM did not arrive whole (a node's write that never landed) fails the commit in
    one line, is removed from staging, and the rerun computes it."""
    ws = fresh(scene, tmp_path)
    staging = tmp_path / "staging"
    for f in depth_stage._files(3):
        write_pfm(staging / f, np.ones((120, 160), np.float32))
    depth_stage.check_complete(staging, [3])  # whole files pass
    cut = staging / depth_stage._files(3)[0]
    cut.write_bytes(cut.read_bytes()[:-100])
    with pytest.raises(GomvsError, match="did not arrive complete"):
        depth_stage.check_complete(staging, [3])
    assert not cut.exists() and not (staging / depth_stage._files(3)[1]).exists()
    depth_stage.check_complete(staging, [])  # nothing expected, nothing to complain about
    assert ws.key("depth") is None


# ------------------------------------------------------------------------------------ local workers
def test_two_workers_match_serial_bit_for_bit(scene, tmp_path):
    ws = fresh(scene, tmp_path)
    r = CliRunner().invoke(cli, ["depth", "-w", str(ws.root), "--workers", "2"], catch_exceptions=False)
    assert r.exit_code == 0, r.output
    assert_same(scene, ws)
    m = ws.manifest("depth")
    assert len(m["workers"]) == 2 and sum(w["items"] for w in m["workers"].values()) == VIEWS
    assert all(w["peak_rss_mb"] > 50 for w in m["workers"].values())
    # Where the views ran is not part of the key: the serial run's options give a cache hit.
    assert depth_stage.run(ws, depth_stage.DepthConf()).cached


def test_normals_from_depth_on_workers_match_serial(scene, tmp_path):
    ws = Workspace(tmp_path / "ws")
    shutil.copytree(scene["serial"], ws.root)
    normals_stage.run(ws, normals_stage.NormalsConf(source="depth"))
    ref = outputs(ws.root, ("normals",))
    normals_stage.run(ws, normals_stage.NormalsConf(source="depth", parallel=ParallelConf(workers=2)), force=True)
    assert outputs(ws.root, ("normals",)) == ref and len(ref) == VIEWS
    assert len(ws.manifest("normals")["workers"]) == 2


def test_gomvs_network_on_workers_matches_serial_within_fp_tolerance(scene, tmp_path, shared_dir):
    """The network path (a checkpoint loaded once per worker) gives the serial maps up to float noise."""
    from pipelines.io import read_pfm

    ckpt = shared_dir / "reference" / "golden" / "gomvs_random.ckpt"
    conf = depth_stage.DepthConf(weights=str(ckpt), views=[0, 1, 2, 3], num_views=3, device="cpu")
    a, b = fresh(scene, tmp_path / "a"), fresh(scene, tmp_path / "b")
    depth_stage.run(a, conf)
    depth_stage.run(b, depth_stage.DepthConf(**{**conf.__dict__, "parallel": ParallelConf(workers=2)}))
    assert len(b.manifest("depth")["workers"]) == 2
    for v in conf.views:
        for d in ("depth", "confidence"):
            x, y = (read_pfm(w.path(d, f"{v:08d}.pfm")) for w in (a, b))
            np.testing.assert_allclose(y, x, rtol=1e-4, atol=1e-5)


def _cli(ws: Path, repo: Path, *extra: str) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(repo)}
    return subprocess.Popen([sys.executable, "-m", "gomvs_cli.main", "-q", "depth", "-w", str(ws), *extra],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _descendants(pid: int) -> dict[int, int]:
    """{pid: parent pid} of every live process below ``pid``."""
    parents = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                parents[int(d.name)] = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                pass
    out, frontier = {}, [pid]
    while frontier:
        p = frontier.pop()
        for c, pp in parents.items():
            if pp == p and c not in out:
                out[c] = pp
                frontier.append(c)
    return out


def _workers(driver: int) -> list[int]:
    """Pool workers: forked by the fork server, so grandchildren of the driver."""
    return [c for c, pp in _descendants(driver).items() if pp != driver]


def _wait_for(cond, what: str, timeout: float = 120.0):
    got = wait_until(cond, timeout, 0.05)
    if not got:
        raise AssertionError(f"timed out waiting for {what}")
    return got


def _staged(ws: Path) -> list[Path]:
    return sorted(ws.glob(".staging/depth-*/depth/*.pfm"))


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_killed_worker_is_replaced_and_the_result_is_the_same(scene, tmp_path, repo_dir):
    ws = fresh(scene, tmp_path)
    proc = _cli(ws.root, repo_dir, "--workers", "2")
    _wait_for(lambda: len(_staged(ws.root)) >= 1, "the first view")
    victims = _wait_for(lambda: _workers(proc.pid), "a worker process")
    os.kill(victims[0], signal.SIGKILL)
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err
    assert "worker process died" in err
    assert_same(scene, ws)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def _staged_pass2(ws: Path) -> list[Path]:
    return sorted(ws.glob(".staging/depth-*/pass2/*_conf.pfm"))


def test_killed_driver_keeps_finished_views_and_the_rerun_computes_the_rest(scene, tmp_path, repo_dir):
    """Killed in pass 2 (PatchMatch, the long pass: pass 3 at this size writes all 8 maps within ~20 ms,
    too fast to kill between), the rerun keeps the staged pass-2 maps and computes only the rest."""
    ws = fresh(scene, tmp_path)
    proc = _cli(ws.root, repo_dir, "--workers", "2")
    _wait_for(lambda: len(_staged_pass2(ws.root)) >= 2, "two pass-2 views")
    workers = _workers(proc.pid)
    os.kill(proc.pid, signal.SIGKILL)
    proc.communicate(timeout=60)
    # The workers notice their driver is gone and exit (no orphans computing on).
    _wait_for(lambda: not any(Path(f"/proc/{w}").exists() and "Z" not in _state(w) for w in workers),
              "the orphaned workers to exit", timeout=30)
    assert ws.key("depth") is None and not ws.path("depth").exists()  # not committed: not done
    kept = {p.name: p.stat().st_mtime_ns for p in _staged_pass2(ws.root)}
    assert 2 <= len(kept) < VIEWS and not _staged(ws.root)
    proc = _cli(ws.root, repo_dir, "--workers", "2")
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err
    m = ws.manifest("depth")
    # pass 1 was done for every view, pass 2 only for those not kept, pass 3 for all
    assert sum(w["items"] for w in m["workers_pass2"].values()) == VIEWS - len(kept), m["workers_pass2"]
    assert "workers_pass1" not in m  # no pass-1 work: every view's pass-1 map was resumed from staging
    assert_same(scene, ws)


def _state(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return "Z"


def test_ray_without_the_extra_says_how_to_install(scene, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError, as when it is not installed
    ws = fresh(scene, tmp_path)
    r = CliRunner().invoke(cli, ["depth", "-w", str(ws.root), "--ray", "auto"], catch_exceptions=False)
    assert r.exit_code == 1 and r.output.count("\n") == 1, r.output
    assert 'pip install -e ".[ray]"' in r.output
    assert ws.key("depth") is None


# ------------------------------------------------------------------------------------ Ray
@pytest.fixture(scope="module")
def ray_cluster():
    """A real two-node local Ray cluster, one CPU per node (started once: Ray starts slowly)."""
    pytest.importorskip("ray")
    from ray.cluster_utils import Cluster

    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "include_dashboard": False})
    cluster.add_node(num_cpus=1)
    cluster.wait_for_nodes()
    yield cluster
    cluster.shutdown()


def test_ray_two_nodes_match_serial(scene, tmp_path, ray_cluster):
    ws = fresh(scene, tmp_path)
    depth_stage.run(ws, depth_stage.DepthConf(parallel=ParallelConf(ray=ray_cluster.address)))
    assert_same(scene, ws)
    m = ws.manifest("depth")
    # both nodes computed views (a three-pass method's last pass is quick: count every pass)
    nodes = {w["node"] for k in ("workers_pass1", "workers_pass2", "workers") for w in m.get(k, {}).values()}
    assert len(nodes) == 2, m["workers"]
    assert sum(w["items"] for w in m["workers"].values()) == VIEWS


def _ray_tasks() -> list[int]:
    """This test's Ray worker processes that are running one of our tasks now (Ray titles them
    after the function: ray::_ray_entry; an idle worker is ray::IDLE)."""
    out = []
    for pid in _descendants(os.getpid()):
        try:
            if Path(f"/proc/{pid}/cmdline").read_bytes().startswith(b"ray::_ray_entry"):
                out.append(pid)
        except OSError:
            pass
    return out


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_ray_killed_worker_is_retried_and_finished_views_are_kept(scene, tmp_path, ray_cluster):
    """SIGKILL a Ray worker while it computes a view: Ray retries that task on a fresh worker, the
    views already finished are neither recomputed nor lost, and the result equals the serial run."""
    ws = fresh(scene, tmp_path)
    errors: list[BaseException] = []

    def drive():
        try:
            depth_stage.run(ws, depth_stage.DepthConf(parallel=ParallelConf(ray=ray_cluster.address)))
        except BaseException as e:  # noqa: BLE001 - re-raised in the test's thread
            errors.append(e)

    driver = threading.Thread(target=drive)
    driver.start()
    _wait_for(lambda: _staged(ws.root), "the first view of pass 2")
    kept = {p.name: p.stat().st_mtime_ns for p in _staged(ws.root)}
    victim = _wait_for(_ray_tasks, "a Ray worker computing a view")[0]
    os.kill(victim, signal.SIGKILL)
    driver.join(300)
    assert not driver.is_alive() and not errors, errors
    assert not Path(f"/proc/{victim}").exists() or _state(victim) == "Z"
    m = ws.manifest("depth")
    for section in ("workers_pass1", "workers"):  # every view delivered once: none redone, none lost
        assert sum(w["items"] for w in m[section].values()) == VIEWS, m[section]
    assert len(kept) < VIEWS, "the run ended before the kill: nothing was tested"
    # Views finished before the kill keep their files. The one exception a kill can cause: the
    # victim's own view when its file landed just before the kill (Ray then reruns that task).
    changed = [n for n, t in kept.items() if (ws.root / "depth" / n).stat().st_mtime_ns != t]
    assert len(changed) <= 1, changed
    assert_same(scene, ws)


def test_ray_honours_ray_address_and_runs_normals(scene, tmp_path, ray_cluster, monkeypatch):
    ws = Workspace(tmp_path / "ws")
    shutil.copytree(scene["serial"], ws.root)
    normals_stage.run(ws, normals_stage.NormalsConf(source="depth"))
    ref = outputs(ws.root, ("normals",))
    monkeypatch.setenv("RAY_ADDRESS", ray_cluster.address)
    normals_stage.run(ws, normals_stage.NormalsConf(source="depth", parallel=ParallelConf(ray="auto")), force=True)
    assert outputs(ws.root, ("normals",)) == ref
    assert all("node" in w for w in ws.manifest("normals")["workers"].values())


def test_ray_node_that_cannot_see_the_workspace_fails_in_one_line(scene, tmp_path, ray_cluster, monkeypatch):
    """The driver's token lands where no node can read it: every task refuses, the driver says why."""
    real = parallel.write_token
    monkeypatch.setattr(parallel, "write_token",
                        lambda folder: (str(tmp_path / "not-shared" / parallel.TOKEN_NAME), real(folder)[1]))
    ws = fresh(scene, tmp_path)
    r = CliRunner().invoke(cli, ["-q", "depth", "-w", str(ws.root), "--ray", ray_cluster.address],
                           catch_exceptions=False)
    assert r.exit_code == 1 and r.output.count("\n") == 1, r.output
    assert "cannot see the workspace" in r.output and "same path" in r.output
    assert ws.key("depth") is None and not ws.path("depth").exists()
