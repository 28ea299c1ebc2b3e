"""Pass 3 of the training-free method (`recount`): each view's confidence recounted against its
neighbours' final maps (pipelines/depth/classic/recount.py) as a phase of the depth stage: which views
each pass computes, resume, the depth left as pass 2 made it, and what the recounted confidence means.
A tiny synthetic scene (6 views, 128x96) imported into a workspace."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pipelines.cameras import import_scene
from pipelines.depth import job
from pipelines.depth import stage as depth_stage
from pipelines.depth.classic import native
from pipelines.depth.classic import recount as R
from pipelines.depth.classic.options import ClassicConf
from pipelines.errors import GomvsError
from pipelines.io import read_pfm
from pipelines.workspace import Workspace

TINY = {"factors": [2, 1], "ndepths": [32, 6], "range_steps": [2.0], "windows": [5, 5], "dilations": [[1, 2], [1]]}
MAX = {"recount": "max", "recount_views": 4}


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    from pipelines.synth import render_scene

    return render_scene(tmp_path_factory.mktemp("synth") / "obj", kind="object", views=6, size=(128, 96), seed=23,
                        points=5000)


def _ws(path, scene):
    ws = Workspace(path / "ws")
    import_scene.run(ws, import_scene.ImportConf(scene=scene))
    return ws


def _conf(views=None, **options):
    return depth_stage.DepthConf(method="classic", device="cpu", num_views=3, views=views,
                                 method_options={**TINY, **options})


def _maps(ws, v):
    return read_pfm(ws.path("depth", f"{v:08d}.pfm")), read_pfm(ws.path("confidence", f"{v:08d}.pfm"))


def test_third_pass_recounts_confidence_and_keeps_pass2_depth(scene, tmp_path, monkeypatch):
    off, on = _ws(tmp_path / "off", scene), _ws(tmp_path / "on", scene)
    depth_stage.run(off, _conf(recount="off"))
    calls, failed = [], []
    real = R.recount_sample

    def flaky(s, *a):
        calls.append(s["view_id"])
        if s["view_id"] == 3 and not failed:
            failed.append(3)
            raise KeyboardInterrupt
        return real(s, *a)

    monkeypatch.setattr(R, "recount_sample", flaky)
    with pytest.raises(KeyboardInterrupt):
        depth_stage.run(on, _conf(**MAX))
    assert on.key("depth") is None  # nothing half-committed
    done = set(calls[:-1])
    calls.clear()
    m = depth_stage.run(on, _conf(**MAX)).manifest
    assert set(calls) == set(range(6)) - done and calls.count(3) == 1  # pass 3 resumed, passes 1-2 not rerun
    assert m["fusion_conf_thresh"] == pytest.approx(0.4) and m["options"]["classic"]["recount"] == "max"
    assert not (on.path("depth") / "pass2").exists() and not on.path("pass2").exists()  # pass-2 maps stay in staging
    gained, right_gained = 0, []
    for v in range(6):
        (d0, c0), (d1, c1) = _maps(off, v), _maps(on, v)
        assert np.array_equal(d0, d1)  # the depth is pass 2's
        assert (c1 >= c0).all()  # "max" only adds confidence
        gt = read_pfm(scene / "gt" / "depth" / f"{v:08d}.pfm")
        new = (c1 > 0.4) & (c0 <= 0.4) & (gt > 0)
        gained += int(new.sum())
        right_gained.append((np.abs(d1 - gt) < 0.02 * gt)[new])
    right = np.concatenate(right_gained)
    assert gained > 50 and right.mean() > 0.8  # it confirms right depth the pass-1 maps could not


def test_a_subset_run_refines_the_neighbours_it_needs(scene, tmp_path):
    full, part = _ws(tmp_path / "full", scene), _ws(tmp_path / "part", scene)
    depth_stage.run(full, _conf(**MAX))
    depth_stage.run(part, _conf(views=[4], **MAX))
    for sub in ("depth", "confidence"):  # a view's maps do not depend on which others were asked for
        assert full.path(sub, "00000004.pfm").read_bytes() == part.path(sub, "00000004.pfm").read_bytes()
    assert not part.path("depth", "00000000.pfm").exists()


def _two_views(d_ref, d_nb, rel_shift=0.0):
    """A reference and one neighbour 10 % of the depth to its side, both looking at a plane at d."""
    h, w = d_ref.shape
    K = torch.tensor([[100.0, 0, w / 2], [0, 100.0, h / 2], [0, 0, 1]])
    E0 = torch.eye(4)
    E1 = torch.eye(4)
    E1[0, 3] = -0.1 * float(d_ref.mean())
    return torch.stack([K, K]), torch.stack([E0, E1]), d_ref, d_nb * (1 + rel_shift)


def test_recount_votes_need_agreeing_neighbours(monkeypatch):
    h, w = 40, 48
    y, x = torch.meshgrid(torch.arange(h).float(), torch.arange(w).float(), indexing="ij")
    img = (0.5 + 0.4 * torch.sin(x / 2.0) * torch.cos(y / 3.0)).expand(1, 3, h, w)  # smooth texture: no flat window
    d = torch.full((h, w), 2.0)
    K, E, dr, dn = _two_views(d, d)
    low = torch.zeros(h, w)
    one = R.recount(img, K, E, dr, low, [dn], ClassicConf(recount="max", recount_need=1))
    inner = one[:, 10:-10]  # away from where the neighbour's frame ends
    assert (inner == 1).all()
    two = R.recount(img, K, E, dr, low, [dn], ClassicConf(recount="max", recount_need=2))
    assert torch.allclose(two[:, 10:-10], torch.tensor(0.5))  # one vote of two
    # a neighbour that saw the surface 5 % further away: 0.48 px of parallax here, within the pixel
    # test but not within 1 % of depth; 20 % further: 1.7 px, no vote at all
    _, _, _, near = _two_views(d, d, rel_shift=0.05)
    _, _, _, far = _two_views(d, d, rel_shift=0.2)
    strict = ClassicConf(recount="max", recount_need=1, recount_pixel_vote=0.0)
    assert (R.recount(img, K, E, dr, low, [near], strict) == 0).all()
    half = R.recount(img, K, E, dr, low, [near], ClassicConf(recount="max", recount_need=1, recount_pixel_vote=0.5))
    assert torch.allclose(half[:, 10:-10], torch.tensor(0.5))
    assert (R.recount(img, K, E, dr, low, [far], ClassicConf(recount="max", recount_need=1)) == 0).all()
    kept = torch.full((h, w), 0.75)
    assert (R.recount(img, K, E, dr, kept, [far], strict) == 0.75).all()  # max keeps pass 2's
    assert (R.recount(img, K, E, dr, kept, [far], ClassicConf(recount="replace", recount_need=1)) == 0).all()
    assert (R.recount(img, K, E, dr, kept, [dn], ClassicConf(recount="off")) == 0.75).all()  # off: pass 2's
    monkeypatch.setattr(native, "geo_lib", lambda: None)  # the torch path counts the same votes
    assert torch.equal(R.recount(img, K, E, dr, low, [near], ClassicConf(recount="max", recount_need=1,
                                                                       recount_pixel_vote=0.5)), half)
    flat = torch.full_like(img, 0.5)  # no signal of its own: flat_votes (3) strict votes needed, one given
    assert (R.recount(flat, K, E, dr, low, [dn], ClassicConf(recount="max", recount_need=1)) == 0).all()


def test_recount_options_are_checked():
    with pytest.raises(GomvsError, match="recount"):
        ClassicConf.checked({"recount": "sometimes"})
    with pytest.raises(GomvsError, match="recount"):
        ClassicConf.checked({"recount_need": 0})
    assert R.neighbours([3, 3, 0, 5, 1, 2], 0, {1, 2, 3, 5}, 3) == [3, 5, 1]


def test_a_staged_map_that_did_not_arrive_stops_the_next_pass(scene, tmp_path, monkeypatch):
    """A pass-2 map missing from staging (a node's write that never reached shared storage) must not
    leave pass 3 counting one vote fewer: one line, nothing committed, and the rerun computes it."""
    from pipelines.depth import job as depth_job

    ws = _ws(tmp_path, scene)
    real = depth_job.DepthJob._run_phase

    def lost(self, ws_, out, predict, p, device):
        real(self, ws_, out, predict, p, device)
        if self.phase == "pass2" and p.view == 2:
            for f in depth_job._pass2_files(2):
                (out.dir / f).unlink()

    monkeypatch.setattr(depth_job.DepthJob, "_run_phase", lost)
    with pytest.raises(GomvsError, match="pass-2 maps of 1 view.*00000002"):
        depth_stage.run(ws, _conf(**MAX))
    assert ws.key("depth") is None
    monkeypatch.setattr(depth_job.DepthJob, "_run_phase", real)
    depth_stage.run(ws, _conf(**MAX))
    clean = _ws(tmp_path / "clean", scene)
    depth_stage.run(clean, _conf(**MAX))
    for v in range(6):
        for a, b in zip(_maps(ws, v), _maps(clean, v)):
            assert np.array_equal(a, b)


def test_pass3_reads_only_the_reference_image(scene, tmp_path, monkeypatch):
    """Pass 3's neighbours vote with their depth maps: its sample holds the reference image only,
    with every view's camera as the full sample has it, and the recount is the same either way."""
    from pipelines.depth import views as V

    ws = _ws(tmp_path, scene)
    conf = _conf(**MAX)
    plans, _ = V.plan_views(ws, conf)
    plan = job.recount_plans(ws, plans[:1], plans, 4)[0]
    read = []
    real = V.read_image
    monkeypatch.setattr(V, "read_image", lambda p: read.append(p) or real(p))
    full = V.prepare_sample(ws, plan, conf, torch.device("cpu"))
    n_full = len(read)
    ref = V.prepare_sample(ws, plan, conf, torch.device("cpu"), source_images=False)
    assert n_full == 1 + len(plan.sources) and len(read) - n_full == 1  # the reference only
    assert ref["imgs"].shape[0] == 1 and torch.equal(ref["imgs"][0], full["imgs"][0])
    assert torch.equal(ref["intrinsics"], full["intrinsics"]) and torch.equal(ref["extrinsics"], full["extrinsics"])
    g = torch.Generator().manual_seed(0)
    h, w = full["imgs"].shape[-2:]
    depth = 2.0 + torch.rand(h, w, generator=g)
    nbs = [depth * (1 + 0.01 * torch.rand(h, w, generator=g)) for _ in plan.sources]
    c2 = torch.rand(h, w, generator=g) * 0.5
    cc = ClassicConf(**{**TINY, **MAX})
    a = R.recount_sample(full, depth, c2, nbs, cc)["confidence"]
    b = R.recount_sample(ref, depth, c2, nbs, cc)["confidence"]
    assert torch.equal(a, b) and (a > c2).any()
