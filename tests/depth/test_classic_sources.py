"""Which source views each pass of the training-free method uses (ClassicConf.sources, sweep_sources):
the depth stage gives the method 1 + sources views when --num-views is not set, pass 1 sweeps the best
sweep_sources of them, pass 2 uses all; surface the sweep's sources miss is then found from another
view's pass-1 depth. A tiny synthetic scene (8 views, 128x96)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pipelines import io
from pipelines.cameras import import_scene
from pipelines.depth import stage as depth_stage
from pipelines.depth.classic import mvs
from pipelines.workspace import Workspace

TINY = {"factors": [2, 1], "ndepths": [32, 6], "range_steps": [2.0], "windows": [5, 5], "dilations": [[1, 2], [1]]}


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    from pipelines.synth import render_scene

    return render_scene(tmp_path_factory.mktemp("synth") / "room", kind="room", views=8, size=(128, 96), seed=4321,
                        points=5000)


def _run(scene, root, num_views=None, **options):
    ws = Workspace(root)
    import_scene.run(ws, import_scene.ImportConf(scene=scene))
    depth_stage.run(ws, depth_stage.DepthConf(method="classic", device="cpu", num_views=num_views,
                                              method_options={**TINY, **options}))
    return ws


def _seen_by(scene, v: int, sources: list[int]) -> np.ndarray:
    """[H,W] int: how many of `sources` see view v's GT surface point (GT depth round trip, 0.5 %)."""
    cams = {u: io.read_cam(scene / "cams" / f"{u:08d}_cam.txt") for u in [v, *sources]}
    gt = {u: io.read_pfm(scene / "gt" / "depth" / f"{u:08d}.pfm") for u in cams}
    H, W = gt[v].shape
    ys, xs = np.mgrid[0:H, 0:W]
    X = np.linalg.inv(cams[v].K) @ np.stack([xs.ravel(), ys.ravel(), np.ones(H * W)]) * gt[v].ravel()
    Ei = np.linalg.inv(cams[v].extrinsic)
    Xw = Ei[:3, :3] @ X + Ei[:3, 3:]
    n = np.zeros(H * W, int)
    for u in sources:
        Xc = cams[u].extrinsic[:3, :3] @ Xw + cams[u].extrinsic[:3, 3:]
        z = np.maximum(Xc[2], 1e-9)
        uv = cams[u].K @ Xc
        px, py = np.round(uv[0] / z).astype(int), np.round(uv[1] / z).astype(int)
        ins = (Xc[2] > 0) & (px >= 0) & (px < W) & (py >= 0) & (py < H)
        gz = np.zeros(H * W)
        gz[ins] = gt[u][py[ins], px[ins]]
        n += ins & (np.abs(gz - Xc[2]) < 0.005 * Xc[2])
    return n.reshape(H, W) * (gt[v] > 0)


def test_the_sweep_takes_the_best_sources_and_pass_2_all(scene, tmp_path, monkeypatch):
    swept, refined, depth1 = [], [], {}
    real_estimate, real_predict, real_refine = mvs.estimate, mvs.predict, mvs.refine

    def estimate(imgs, *a, **k):
        swept.append(imgs.shape[0])
        return real_estimate(imgs, *a, **k)

    def predict(sample, conf=None):
        out = real_predict(sample, conf)
        depth1.setdefault(sample["view_id"], []).append(out["depth"])
        return out

    def refine(sample, d1, srcs, conf=None):
        refined.append(len(srcs))
        return real_refine(sample, d1, srcs, conf)

    monkeypatch.setattr(mvs, "estimate", estimate)
    monkeypatch.setattr(mvs, "predict", predict)
    monkeypatch.setattr(mvs, "refine", refine)
    wide = _run(scene, tmp_path / "wide", sources=5, sweep_sources=2)
    assert set(swept) == {3} and set(refined) == {5}  # the sweep: reference + best 2; pass 2: all 5
    narrow = _run(scene, tmp_path / "narrow", num_views=3, sources=5, sweep_sources=2)  # --num-views wins
    assert set(refined[-8:]) == {2}
    assert all(torch.equal(a, b) for a, b in depth1.values())  # the same sweep either way
    # where the sweep's 2 sources see nothing of the surface, pass 2 finds it from the other views
    gain = []
    for v in range(8):
        plan = depth_stage.plan_views(wide, depth_stage.DepthConf(num_views=6))[0][v]
        gt = io.read_pfm(scene / "gt" / "depth" / f"{v:08d}.pfm")
        hole = (_seen_by(scene, v, plan.sources[:2]) == 0) & (_seen_by(scene, v, plan.sources[2:]) > 0)
        for ws in (wide, narrow):
            d = io.read_pfm(ws.path("depth", f"{v:08d}.pfm"))
            gain.append(((np.abs(d - gt) < 0.01 * gt) & hole).sum())
        gain.append(hole.sum())
    hit_wide, hit_narrow, n = (sum(gain[i::3]) for i in range(3))
    # measured 0.266 against 0.121 of 9543 such pixels
    assert n > 2000 and hit_wide / n > hit_narrow / n + 0.08, (hit_wide / n, hit_narrow / n, n)
    # extra_vis "confirm" (a later source scores a candidate or a PatchMatch plane only where its own
    # pass-1 depth confirms it, ClassicConf.extra_reach) keeps most of that gain: these are the pixels
    # where it does see the surface
    confirm = _run(scene, tmp_path / "confirm", sources=5, sweep_sources=2, extra_vis="confirm")
    hit = 0
    for v in range(8):
        plan = depth_stage.plan_views(wide, depth_stage.DepthConf(num_views=6))[0][v]
        gt = io.read_pfm(scene / "gt" / "depth" / f"{v:08d}.pfm")
        hole = (_seen_by(scene, v, plan.sources[:2]) == 0) & (_seen_by(scene, v, plan.sources[2:]) > 0)
        hit += ((np.abs(io.read_pfm(confirm.path("depth", f"{v:08d}.pfm")) - gt) < 0.01 * gt) & hole).sum()
    assert hit / n > hit_narrow / n + 0.09, (hit / n, hit_narrow / n)  # measured 0.254 against 0.121
    assert depth_stage.views_per_sample(depth_stage.DepthConf(method_options={"sources": 5}), "classic") == 6
    assert depth_stage.views_per_sample(depth_stage.DepthConf(num_views=3), "classic") == 3
    assert depth_stage.views_per_sample(depth_stage.DepthConf(), "gomvs") == 5  # the network's official 5
    assert depth_stage.views_per_sample(depth_stage.DepthConf(), "classic") == 5  # the default: as before


def test_repeated_sources_vote_once_after_the_sweeps_own():
    E = torch.eye(4).repeat(5, 1, 1)
    for j in range(5):
        E[j, 0, 3] = float(j)
    E[3], E[4] = E[1], E[1]  # the stage's padding: the first source repeated
    sample = {"imgs": torch.rand(5, 3, 8, 8), "extrinsics": E, "intrinsics": torch.eye(3).repeat(5, 1, 1)}
    srcs = [torch.full((8, 8), float(j)) for j in range(1, 5)]
    out, kept = mvs._distinct_sources(sample, srcs, keep=2)
    assert out["imgs"].shape[0] == 3 and [float(s[0, 0]) for s in kept] == [1.0, 2.0]
    out, kept = mvs._distinct_sources(sample, srcs, keep=3)  # within the sweep's sources: kept (as before)
    assert out["imgs"].shape[0] == 4 and [float(s[0, 0]) for s in kept] == [1.0, 2.0, 3.0]
    assert torch.equal(out["imgs"][3], sample["imgs"][3])
