"""Issue #13, fault injection: SIGKILL `gomvs reconstruct` at 20 random points over every stage.

Each child is a real process running `gomvs reconstruct` (forked from a server that imported the
package once, so a run costs its work, not a torch import) and is killed with SIGKILL from here.
A kill aims at a stage: the child is killed a random time after that stage's staging folder
appears, drawn over the stage's duration in an uninterrupted run (so commits are hit too). Kills
are chained (each run resumes what the killed one left, and is killed in its turn); the run that
finally completes must leave a workspace whose outputs are byte-identical to the uninterrupted
run's (tests/helpers.py outputs_digest), with no staging left behind.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import random
import signal
import time
from pathlib import Path

import pytest
from helpers import gomvs_child, outputs_digest

from pipelines.workspace import Workspace

STAGES = ("sfm", "normals", "depth", "fuse")
# Kill targets of one chain (a fresh workspace, each run resuming the last); chains until 20 kills.
CHAIN = ("sfm", "normals", "depth", "depth", "fuse")
KILLS = 20


@pytest.fixture(scope="module")
def server():
    ctx = mp.get_context("forkserver")
    ctx.set_forkserver_preload(["helpers", "gomvs_cli.main", "pipelines.reconstruct", "pipelines.depth.classic.mvs",
                                "pipelines.fusion", "pipelines.cameras.import_scene", "pipelines.normals.stage"])
    return ctx


def start(ctx, scene: Path, ws: Path, log: Path):
    p = ctx.Process(target=gomvs_child, args=(["reconstruct", str(scene), "-w", str(ws), "--max-size", "128x96"],
                                              str(log)))
    p.start()
    return p


def landed(ws: Path, keys: dict[str, str]) -> str:
    """The first stage not yet done as in the uninterrupted run (where the kill landed)."""
    w = Workspace(ws)
    for s in STAGES:
        m = w.manifest(s)
        if not m or m.get("key") != keys[s] or w.damage(s, m):
            return s
    return "done"


def test_sigkill_anywhere_then_rerun_gives_the_same_workspace(server, tmp_path):
    from pipelines.synth import render_scene

    scene = render_scene(tmp_path / "scene", kind="object", views=5, size=(128, 96), seed=21, points=3000)
    ref = tmp_path / "ref"
    p = start(server, scene, ref, tmp_path / "ref.log")
    p.join(300)
    assert p.exitcode == 0, (tmp_path / "ref.log").read_text()
    w = Workspace(ref)
    keys = {s: w.manifest(s)["key"] for s in STAGES}
    seconds = {s: w.manifest(s)["seconds"] for s in STAGES}
    expect = outputs_digest(ref)

    rng = random.Random(1313)
    hits: dict[str, int] = {}
    kills = chains = 0

    def chain(aims: tuple[str, ...], budget: int) -> int:
        """One fresh workspace, killed at each aim in turn (at most ``budget`` kills), then run to the
        end and compared with the uninterrupted run; returns the kills that landed."""
        nonlocal chains
        chains += 1
        ws, landed_here = tmp_path / f"ws{chains}", 0
        for k, aim in enumerate(aims):
            now = landed(ws, keys)
            if now == "done" or landed_here == budget:
                break
            target = max(aim, now, key=STAGES.index)  # a stage done already is not run again
            log = tmp_path / f"run{chains}-{k}.log"
            p = start(server, scene, ws, log)
            t_end = time.monotonic() + 300
            while p.is_alive() and time.monotonic() < t_end:  # wait for the target stage to begin
                if any((ws / ".staging").glob(f"{target}-*")):
                    break
                time.sleep(0.002)
            time.sleep(rng.uniform(0.0, seconds[target] * 1.1 + 0.01))
            if p.is_alive():
                os.kill(p.pid, signal.SIGKILL)
            p.join(60)
            assert p.exitcode in (0, -signal.SIGKILL), log.read_text()
            if p.exitcode == 0:  # it finished before the kill: a completed rerun, checked below
                hits["finished first"] = hits.get("finished first", 0) + 1
                break
            landed_here += 1
            where = landed(ws, keys)
            hits[where] = hits.get(where, 0) + 1
        log = tmp_path / f"run{chains}-final.log"
        p = start(server, scene, ws, log)
        p.join(300)
        assert p.exitcode == 0, log.read_text()
        assert outputs_digest(ws) == expect, f"chain {chains}: {log.read_text()}"
        left = [q.name for q in (ws / ".staging").iterdir() if not q.name.startswith(("lock", ".lock"))]
        assert left == [], left
        return landed_here

    while kills < KILLS:
        assert chains <= 3 * KILLS // len(CHAIN), hits
        kills += chain(CHAIN, KILLS - kills)
    # A resumed depth run is shorter than the uninterrupted one, so a chain often finishes before
    # its fuse kill (fast machines): aim a few more chains straight at a stage no kill landed in yet.
    for stage in ("sfm", "depth", "fuse"):
        for _ in range(6):
            if stage in hits:
                break
            kills += chain((stage,), 1)
    print(f"{kills} SIGKILLs in {chains} chains; where the workspace stood after each (first stage not done):",
          hits)
    assert {"sfm", "depth", "fuse"} <= set(hits), hits
