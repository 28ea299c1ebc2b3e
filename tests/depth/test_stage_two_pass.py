"""The depth stage with the two-pass training-free method (`classic`) and the one-pass `classic-sweep`:
which views each pass computes, resume of both passes, the fusion threshold each method records,
bit-identical reruns. A tiny synthetic scene (6 views, 128x96) imported into a workspace."""

from __future__ import annotations

import numpy as np
import pytest

from pipelines.cameras import import_scene
from pipelines.depth import stage as depth_stage
from pipelines.depth.classic import mvs
from pipelines.io import read_pfm
from pipelines.workspace import Workspace

TINY = {"factors": [2, 1], "ndepths": [32, 6], "range_steps": [2.0], "windows": [5, 5], "dilations": [[1, 2], [1]],
        "recount": "off"}  # pass 2's confidence (tests/depth/test_classic_recount.py: pass 3)


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    from pipelines.synth import render_scene

    return render_scene(tmp_path_factory.mktemp("synth") / "obj", kind="object", views=6, size=(128, 96), seed=21,
                        points=5000)


def _ws(tmp_path, scene):
    ws = Workspace(tmp_path / "ws")
    import_scene.run(ws, import_scene.ImportConf(scene=scene))
    return ws


def _conf(method="classic", **kw):
    return depth_stage.DepthConf(method=method, device="cpu", num_views=3, method_options=dict(TINY), **kw)


def test_two_pass_views_resume_and_threshold(scene, tmp_path, monkeypatch):
    ws = _ws(tmp_path, scene)
    first, second = [], []
    real_predict, real_refine = mvs.predict, mvs.refine
    monkeypatch.setattr(mvs, "predict", lambda s, c=None: (first.append(s["view_id"]), real_predict(s, c))[1])

    def flaky(s, d1, srcs, c=None):
        second.append(s["view_id"])
        assert d1 is not None and len(srcs) == 2 and all(x is not None for x in srcs)
        if s["view_id"] == 1 and second.count(1) == 1:
            raise KeyboardInterrupt
        return real_refine(s, d1, srcs, c)

    monkeypatch.setattr(mvs, "refine", flaky)
    with pytest.raises(KeyboardInterrupt):
        depth_stage.run(ws, _conf(views=[0, 1]))
    assert ws.key("depth") is None and not ws.path("depth").exists()  # nothing half-committed
    plans, _ = depth_stage.plan_views(ws, _conf())
    needed = {v for p in plans if p.view in (0, 1) for v in [p.view, *p.sources]}
    assert sorted(first) == sorted(needed) and len(needed) > 2  # pass 1 on the views and their sources
    first.clear()
    m = depth_stage.run(ws, _conf(views=[0, 1])).manifest
    assert first == [] and second[-1] == 1 and second.count(0) == 1  # both passes resumed
    assert m["method"] == "classic" and m["fusion_conf_thresh"] == pytest.approx(0.4)
    assert not (ws.path("depth") / "pass1").exists()  # pass-1 maps stay in staging
    # Confidence counts the views that agree (two votes for 1.0; a source within a pixel but not
    # within 1 % of depth counts half a vote), and it means right depth.
    c, d = read_pfm(ws.path("confidence", "00000000.pfm")), read_pfm(ws.path("depth", "00000000.pfm"))
    gt = read_pfm(scene / "gt" / "depth" / "00000000.pfm")
    assert set(np.unique(c)) <= {0.0, 0.25, 0.5, 0.75, 1.0}
    right = (np.abs(d - gt) < 0.02 * gt) & (gt > 0)
    sure, unsure = (c == 1.0) & (gt > 0), (c == 0.0) & (gt > 0)
    assert sure.mean() > 0.08 and right[sure].mean() > 0.9 and right[unsure].mean() < 0.5


def test_reruns_are_bit_identical_and_sweep_is_one_pass(scene, tmp_path, monkeypatch):
    a = _ws(tmp_path / "a", scene)
    b = _ws(tmp_path / "b", scene)
    for ws in (a, b):
        depth_stage.run(ws, _conf(views=[2]))
    for sub in ("depth", "confidence"):
        assert a.path(sub, "00000002.pfm").read_bytes() == b.path(sub, "00000002.pfm").read_bytes()
    calls = []
    monkeypatch.setattr(mvs, "refine", lambda *x, **k: calls.append(1))
    m = depth_stage.run(a, _conf("classic-sweep", views=[2])).manifest
    assert calls == [] and m["method"] == "classic-sweep" and m["fusion_conf_thresh"] == pytest.approx(0.3)
