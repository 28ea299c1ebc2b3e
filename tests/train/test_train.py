"""`gomvs train`: a CPU smoke run on tiny synthetic scenes, strict reload, exact resume, bad input.

Tiny on purpose (64x64, 3 views, 8/4/2 hypotheses, one CPU thread): the whole file stays well under a
minute. One thread is also the fastest setting on a busy shared CPU.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from click.testing import CliRunner

from gomvs_cli.main import cli
from pipelines.depth.gomvs_net import load_gomvs
from pipelines.errors import GomvsError
from pipelines.io import Camera, write_cam, write_pair, write_pfm
from pipelines.train import TrainConf, run
from pipelines.train.augment import prepare
from pipelines.train.datasets import DTUTrain, SyntheticScenes
from pipelines.train.loaders import build_datasets

TINY = dict(data="synthetic", size=(64, 64), views=3, ndepths=(8, 4, 2), synth_scenes=2, threads=1,
            val_samples=1, log_every=1000, seed=3)
STEPS, SAVE = 20, 10


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    out = tmp_path_factory.mktemp("smoke")
    record = run(TrainConf(out=out, steps=STEPS, save_every=SAVE, **TINY))
    return out, record


def test_loss_falls_and_record_is_written(smoke):
    out, record = smoke
    ckpt = torch.load(out / "last.ckpt", weights_only=True)
    losses = [r["loss"] for r in ckpt["history"]]
    assert len(losses) == STEPS and all(np.isfinite(losses))
    # Two scenes cycled: the network must fit them. The first steps average ~8 (CE summed over 3
    # stages x2); a falling loss ends well below that.
    assert np.mean(losses[-5:]) < 0.85 * np.mean(losses[:5]), losses
    assert ckpt["step"] == STEPS and set(ckpt) >= {"model", "optimizer", "epoch", "step"}
    rec = json.loads((out / "train_record.json").read_text())
    assert rec["steps"] == STEPS and rec["status"] == "done"
    assert rec["final"]["loss"] == pytest.approx(record["final"]["loss"])
    assert np.isfinite(rec["validation"]["loss"]) and 0 <= rec["validation"]["within_1pct"] <= 1
    assert rec["hardware"]["device"] == "cpu"


def test_checkpoint_loads_strict_and_reproduces_outputs(smoke):
    out, _ = smoke
    ckpt = torch.load(out / "last.ckpt", weights_only=True)
    model = load_gomvs(out / "last.ckpt", ndepths=TINY["ndepths"])  # strict=True inside
    ref_keys = Path(__file__).resolve().parents[3] / "shared/reference/golden/state_dict.tsv"
    if ref_keys.is_file():  # the official parameter names, exactly
        names = [ln.split("\t")[0] for ln in ref_keys.read_text().splitlines() if ln.strip()]
        assert set(names) <= set(ckpt["model"]) and len(ckpt["model"]) - len(names) <= 60  # + BN counters
    ds = SyntheticScenes(views=3, size=(64, 64), seed=99, split="val")
    batch = torch.utils.data.default_collate([prepare(ds[0], (64, 64))])
    with torch.no_grad():
        depth = model(batch["imgs"], batch["proj"], batch["depth_values"], batch["normal"])["depth"]
    dv = batch["depth_values"][0]
    assert torch.isfinite(depth).all()
    # WTA depth of a trained model lies inside the (unclamped but centred) hypothesis range
    assert depth.min() > dv[0] - 0.2 * (dv[-1] - dv[0]) and depth.max() < dv[-1] + 0.2 * (dv[-1] - dv[0])


def test_resume_reproduces_the_uninterrupted_run(smoke, tmp_path):
    out, _ = smoke
    full = torch.load(out / "last.ckpt", weights_only=True)["history"]
    mid = out / f"model_{SAVE:07d}.ckpt"
    assert torch.load(mid, weights_only=True)["step"] == SAVE
    run(TrainConf(out=tmp_path, steps=STEPS, resume=mid, **TINY))
    resumed = torch.load(tmp_path / "last.ckpt", weights_only=True)["history"]
    assert [r["step"] for r in resumed] == list(range(1, STEPS + 1))
    a = np.array([r["loss"] for r in full[SAVE:]])
    b = np.array([r["loss"] for r in resumed[SAVE:]])
    np.testing.assert_allclose(b, a, rtol=1e-4)


# ----------------------------------------------------------------------------------------- DTU layout
def _dtu_layout(root: Path, scan: str = "scan2", n_views: int = 3, rng=None) -> dict:
    """A tiny dataset in the MVSNet DTU training layout; returns the GT it encodes."""
    rng = rng or np.random.default_rng(0)
    (root / "Cameras/train").mkdir(parents=True)
    (root / f"Rectified/{scan}_train").mkdir(parents=True)
    (root / f"Depths_raw/{scan}").mkdir(parents=True)
    write_pair(root / "Cameras/pair.txt", {v: [(u, 1.0) for u in range(n_views) if u != v] for v in range(n_views)})
    K160 = np.array([[90.0, 0, 80], [0, 90.0, 64], [0, 0, 1]])  # the files' K is at 160x128
    gt = {}
    for v in range(n_views):
        E = np.eye(4)
        E[0, 3] = -0.1 * v
        write_cam(root / f"Cameras/train/{v:08d}_cam.txt", Camera(E, K160, 425.0, 2.5))
        for light in range(7):
            img = rng.integers(0, 255, (512, 640, 3), dtype=np.uint8)
            cv2.imwrite(str(root / f"Rectified/{scan}_train/rect_{v + 1:03d}_{light}_r5000.png"), img)
        crop = rng.uniform(500, 800, (512, 640)).astype(np.float32)
        vis = (rng.uniform(0, 1, (512, 640)) > 0.3).astype(np.uint8) * 200
        # invert the loader's "nearest 1600x1200 -> 800x600, centre crop 640x512": pad and repeat x2
        full = np.zeros((600, 800), np.float32)
        full[44:556, 80:720] = crop
        fvis = np.zeros((600, 800), np.uint8)
        fvis[44:556, 80:720] = vis
        write_pfm(root / f"Depths_raw/{scan}/depth_map_{v:04d}.pfm", full.repeat(2, 0).repeat(2, 1))
        cv2.imwrite(str(root / f"Depths_raw/{scan}/depth_visual_{v:04d}.png"), fvis.repeat(2, 0).repeat(2, 1))
        gt[v] = (crop, vis > 10)
    return {"K": K160, "gt": gt}


def test_dtu_loader_reads_the_official_layout(tmp_path):
    info = _dtu_layout(tmp_path)
    ds = DTUTrain(tmp_path, ["scan2"], views=3, lights=[3], normal_root=None)
    assert len(ds) == 3  # 3 reference views x 1 light
    s = ds[1]
    crop, mask = info["gt"][1]
    np.testing.assert_array_equal(s["depth"], crop)
    np.testing.assert_array_equal(s["mask"], mask)
    np.testing.assert_allclose(s["K"][0][:2], info["K"][:2] * 4)  # images are 640x512
    # 192 hypotheses from 425 with the interval x1.06 (DTU training)
    np.testing.assert_allclose(s["depth_values"][[0, 1, -1]], [425, 425 + 2.65, 425 + 191 * 2.65], rtol=1e-5)
    p = prepare(s, (640, 512))
    np.testing.assert_array_equal(p["depth"]["stage1"].numpy(), crop[::4, ::4])
    np.testing.assert_allclose(p["proj"]["stage1"][0, 1, :3, :3].numpy(), info["K"], rtol=1e-6)
    assert p["imgs"].shape == (3, 3, 512, 640) and s["id"] == "scan2/light3/view1"


def test_missing_file_is_named(tmp_path):
    _dtu_layout(tmp_path / "dtu", n_views=3)
    victim = tmp_path / "dtu/Rectified/scan2_train/rect_002_4_r5000.png"
    victim.unlink()
    (tmp_path / "dtu/Rectified/scan2_train/rect_003_6_r5000.png").unlink()  # later in read order (light 6)
    with pytest.raises(GomvsError, match="missing file .*rect_002_4_r5000.png"):
        build_datasets(TrainConf(data="dtu", root=tmp_path / "dtu", val_scans=[], size=(640, 512), views=3,
                                 steps=1, lr=1e-3, lrepochs="1:2", interval_ratios=(4, 1, 0.5), interval_scale=1.06))
    res = CliRunner().invoke(cli, ["train", "--data", "dtu", "--root", str(tmp_path / "dtu"), "--out",
                                   str(tmp_path / "o"), "--val-scans", ""])
    assert res.exit_code == 1
    errors = [ln for ln in res.output.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1 and "rect_002_4_r5000.png" in errors[0] and "Traceback" not in res.output


def test_checkpoint_of_another_architecture_fails_with_one_line(tmp_path):
    other = torch.nn.Sequential(torch.nn.Conv2d(3, 8, 3), torch.nn.BatchNorm2d(8))
    bad = tmp_path / "casmvsnet.ckpt"
    torch.save({"model": other.state_dict(), "epoch": 3}, bad)
    with pytest.raises(GomvsError, match="does not match the GoMVS network"):
        run(TrainConf(out=tmp_path / "o", steps=2, init=bad, **TINY))
    res = CliRunner().invoke(cli, ["train", "--out", str(tmp_path / "o2"), "--steps", "2", "--size", "64x64",
                                   "--init", str(bad)])
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert res.exit_code == 1 and len(lines) == 1 and "does not match" in lines[0]
    assert not (tmp_path / "o2" / "last.ckpt").exists()


class _PoisonAt(torch.utils.data.Dataset):
    """Synthetic scenes, but sample ``bad`` has a NaN depth range (as a corrupt cam file would give)."""

    shuffle = False

    def __init__(self, base, bad: int) -> None:
        self.base, self.bad = base, bad

    def __len__(self):
        return len(self.base)

    def __getitem__(self, i):
        s = dict(self.base[i])
        if i == self.bad:
            s["depth_values"] = np.full_like(s["depth_values"], np.nan)
            s["id"] = "poisoned-sample"
        return s


def test_nan_loss_stops_with_step_and_batch_and_keeps_last_good(tmp_path):
    base = SyntheticScenes(views=3, size=(64, 64), seed=3, num_scenes=2)
    with pytest.raises(GomvsError) as e:
        run(TrainConf(out=tmp_path, steps=8, save_every=2, **TINY), train_set=_PoisonAt(base, bad=4))
    msg = str(e.value)
    assert "\n" not in msg and "step 5" in msg and "poisoned-sample" in msg and "last.ckpt" in msg
    ckpt = torch.load(tmp_path / "last.ckpt", weights_only=True)
    assert ckpt["step"] == 4 and len(ckpt["history"]) == 4
    assert all(torch.isfinite(t).all() for t in ckpt["model"].values() if t.is_floating_point())
    load_gomvs(tmp_path / "last.ckpt", ndepths=TINY["ndepths"])
    rec = json.loads((tmp_path / "train_record.json").read_text())
    assert rec["status"].startswith("stopped") and "step 5" in rec["status"]


def test_scale_and_crop_augmentation_keeps_geometry_consistent():
    """After a random zoom + crop, GT depth back-projected through the new K must land on the surface
    seen by the original view: project into the un-augmented camera and compare with its GT depth."""
    from pipelines.geometry import backproject, project
    from pipelines.train.augment import Augment

    raw = SyntheticScenes(views=3, size=(128, 96), seed=5, num_scenes=1)[0]
    aug = Augment(scale=(1.2, 1.6), jitter=0.2, noise=1.0)
    p = prepare(raw, (64, 64), aug, np.random.default_rng(7))
    K_aug = p["proj"]["stage3"][0, 1, :3, :3].numpy().astype(np.float64)
    E = p["proj"]["stage3"][0, 0].numpy().astype(np.float64)
    d_aug = p["depth"]["stage3"].numpy()
    X = backproject(d_aug, K_aug, E)[d_aug > 0]
    uv, z = project(X, raw["K"][0], raw["E"][0])
    ui, vi = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
    inside = (ui >= 0) & (ui < 128) & (vi >= 0) & (vi < 96)
    assert inside.mean() > 0.99
    gt = raw["depth"][vi[inside], ui[inside]]
    ok = gt > 0
    rel = np.abs(gt[ok] - z[inside][ok]) / gt[ok]
    # nearest resampling moves a pixel by < 1 source pixel: on smooth surfaces the depth agrees closely;
    # a few pixels straddle occlusion edges
    assert np.median(rel) < 0.01 and (rel < 0.05).mean() > 0.9
    # the source views' cameras are transformed the same way (same K change for every view)
    K_src = p["proj"]["stage3"][1, 1, :3, :3].numpy()
    np.testing.assert_allclose(K_src, K_aug, rtol=1e-5)
    assert p["imgs"].shape == (3, 3, 64, 64) and 0 <= p["imgs"].min() and p["imgs"].max() <= 1


def test_blendedmvs_layout(tmp_path):
    """BlendedMVS: full-resolution K, depth range from line 11 (min ... max), views = ref + first and
    last sources, mask = GT inside the 192-hypothesis range."""
    from pipelines.train.datasets import BlendedMVSTrain, blendedmvs_scans

    rng = np.random.default_rng(1)
    scan = tmp_path / "5a3ca9cb270f0c1fc6ab5a93"
    for sub in ("blended_images", "cams", "rendered_depth_maps"):
        (scan / sub).mkdir(parents=True)
    n = 6
    write_pair(scan / "cams/pair.txt", {v: [(u, 1.0) for u in range(n) if u != v] for v in range(n)})
    K = np.array([[600.0, 0, 384], [0, 600.0, 288], [0, 0, 1]])
    for v in range(n):
        cam = Camera(np.eye(4), K, 2.0, 0.01, 192, 5.84)
        write_cam(scan / f"cams/{v:08d}_cam.txt", cam)
        cv2.imwrite(str(scan / f"blended_images/{v:08d}.jpg"), rng.integers(0, 255, (576, 768, 3), dtype=np.uint8))
        write_pfm(scan / f"rendered_depth_maps/{v:08d}.pfm", rng.uniform(1.0, 7.0, (576, 768)).astype(np.float32))
    found, val = blendedmvs_scans(tmp_path)
    assert found == [scan.name] and val == []
    ds = BlendedMVSTrain(tmp_path, found, views=5, normal_root=None)
    s = ds[0]
    assert s["images"].shape == (5, 576, 768, 3)
    np.testing.assert_allclose(s["K"][0], K)
    dv = s["depth_values"]
    np.testing.assert_allclose([dv[0], dv[1] - dv[0]], [2.0, 3.84 / 192], rtol=1e-5)
    np.testing.assert_array_equal(s["mask"], (s["depth"] >= dv[0]) & (s["depth"] <= dv[-1]))
    # 4 sources of view 0's list [1..5]: the first two and the last two
    assert ds.metas[0][2] == [1, 2, 4, 5]
    assert s["normal"].shape == (3, 576, 768)
    (scan / "cams/00000003_cam.txt").unlink()
    with pytest.raises(GomvsError, match="missing file .*00000003_cam.txt"):
        BlendedMVSTrain(tmp_path, found, views=5)


def test_loss_is_the_release_ce_and_masks_out_of_range_on_request():
    from pipelines.train.loss import gomvs_loss, stage_ce

    hyp = torch.linspace(1.0, 2.0, 5).view(1, 5, 1, 1).expand(1, 5, 2, 2).contiguous()  # step 0.25
    prob = torch.softmax(torch.randn(1, 5, 2, 2, generator=torch.Generator().manual_seed(0)), 1)
    gt = torch.tensor([[[1.26, 1.9], [3.0, 0.2]]])  # nearest indices 1, 4; two far outside the range
    mask = torch.tensor([[[1.0, 1.0], [1.0, 0.0]]])  # the last pixel has no GT
    p = prob[0]
    nll = [-torch.log(p[1, 0, 0] + 1e-6), -torch.log(p[4, 0, 1] + 1e-6), -torch.log(p[4, 1, 0] + 1e-6)]
    # release: out-of-range GT (3.0) snaps to the last hypothesis
    assert stage_ce(prob, hyp, gt, mask).item() == pytest.approx(float(sum(nll) / 3), rel=1e-5)
    # masking drops it (and keeps the in-range pixels)
    assert stage_ce(prob, hyp, gt, mask, mask_out_of_range=True).item() == pytest.approx(
        float((nll[0] + nll[1]) / 2), rel=1e-5)
    out = {s: {"prob_volume": prob, "depth_values": hyp} for s in ("stage1", "stage2", "stage3")}
    total, parts = gomvs_loss(out, {s: gt for s in out}, {s: mask for s in out}, weights=(1.0, 0.5, 2.0))
    assert total.item() == pytest.approx(2.0 * 3.5 * float(sum(nll) / 3), rel=1e-5)


def test_init_fine_tunes_from_weights_with_a_fresh_optimizer(smoke, tmp_path):
    out, _ = smoke
    first_scratch = torch.load(out / "last.ckpt", weights_only=True)["history"][0]["loss"]
    trained = torch.load(out / "last.ckpt", weights_only=True)["history"][-1]["loss"]
    run(TrainConf(out=tmp_path, steps=1, init=out / "last.ckpt", **TINY))
    ck = torch.load(tmp_path / "last.ckpt", weights_only=True)
    assert ck["step"] == 1 and len(ck["history"]) == 1  # a new run, not a resume
    # starts from the trained weights: its first loss is near the trained level, far below scratch
    assert ck["history"][0]["loss"] < 0.5 * (first_scratch + trained)
