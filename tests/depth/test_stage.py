"""`gomvs depth` end to end: the golden vector through a workspace, resume/cache, bad inputs."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from helpers import forget_file_records

from gomvs_cli.main import cli
from pipelines.depth import job as depth_job
from pipelines.depth import stage as depth_stage
from pipelines.errors import GomvsError
from pipelines.io import Camera, read_cam, read_pfm, write_cam, write_image, write_normal, write_pair
from pipelines.workspace import Workspace


def golden(shared_dir):
    g = shared_dir / "reference" / "golden"
    return g, np.load(g / "inputs.npz"), np.load(g / "outputs.npz")


def build_workspace(root, inp, with_normal=True, pairs=None):
    """The golden inputs as a workspace (golden/README.md, "The same through a workspace")."""
    ws = Workspace(root)
    dv = inp["depth_values"].astype(np.float64)
    run = ws.begin("sfm", {"golden": True}, {}, force=True)
    n_views = inp["imgs"].shape[0]
    for v in range(n_views):
        rgb = np.round(inp["imgs"][v].transpose(1, 2, 0) * 255).astype(np.uint8)
        write_image(run.out("images", f"{v:08d}.png"), rgb)
        p = inp["proj_stage3"][v].astype(np.float64)
        cam = Camera(p[0], p[1, :3, :3], dv[0], (dv[-1] - dv[0]) / 191)
        write_cam(run.out("cams", f"{v:08d}_cam.txt"), cam)
    if pairs is None:
        pairs = {v: [(u, 1.0) for u in range(n_views) if u != v] for v in range(n_views)}
    write_pair(run.out("pair.txt"), pairs)
    run.commit()
    if with_normal:
        write_normal(ws.path("normals", "00000000.npy"), inp["normal"])
    return ws


def invoke(*args):
    return CliRunner().invoke(cli, ["depth", *map(str, args)], catch_exceptions=False)


def test_cli_reproduces_golden_stage3_depth(shared_dir, tmp_path, golden_inprocess):
    """`gomvs import` + `gomvs depth --weights` on the golden scene = the official model, bit for bit.

    The scene is what a user of the release has (PNG images, cam text, pair.txt, a normal .npy);
    the release's loader restated (tests/golden_scene.py) reads exactly the golden inputs from it,
    so the in-process run on those inputs is the reference, and every pixel must equal it."""
    from golden_scene import official_inputs, write_normal_npy, write_scene

    g, inp, out = golden(shared_dir)
    scene = write_scene(tmp_path / "scene", inp)
    write_normal_npy(tmp_path / "normal.npy", inp["normal"])
    loaded = official_inputs(scene, tmp_path / "normal.npy", [0, 1, 2])
    for k in ("imgs", "depth_values", "normal"):
        assert np.array_equal(loaded[k], inp[k]), k
    assert np.array_equal(loaded["intrinsics"], inp["proj_stage3"][:, 1, :3, :3])
    ws = Workspace(tmp_path / "ws")
    r = CliRunner().invoke(cli, ["import", str(scene), "-w", str(ws.root)], catch_exceptions=False)
    assert r.exit_code == 0, r.output
    # The imported cams keep the scene's numbers as written: the depth line is not rewritten.
    for v in range(3):
        assert ws.cam_path(v).read_text().split("\n\n")[-1].split() == \
            (scene / "cams" / f"{v:08d}_cam.txt").read_text().split("\n\n")[-1].split()
    (ws.path("normals")).mkdir()
    (tmp_path / "normal.npy").rename(ws.path("normals", "00000000.npy"))
    r = invoke("-w", ws.root, "--weights", g / "gomvs_random.ckpt", "--views", "0", "--num-views", 3,
               "--precision", "fp32", "--device", "cpu")
    assert r.exit_code == 0, r.output
    d = read_pfm(ws.path("depth", "00000000.pfm"))
    res = golden_inprocess[0]
    assert np.array_equal(d, res["depth"][0].numpy())  # 100 % of pixels, every bit
    ref = out["stage3.depth"]
    assert (np.abs(d - ref) <= 1e-4 * np.abs(ref)).mean() >= 0.9999
    # Confidence = conf3 * resize(conf1) * resize(conf2) (official test.py); stage 3 saved as _3.
    c3 = read_pfm(ws.path("confidence", "00000000_3.pfm"))
    assert np.array_equal(c3, res["stage3"]["photometric_confidence"][0].numpy())
    c = read_pfm(ws.path("confidence", "00000000.pfm"))
    prod = c3 * read_pfm(ws.path("confidence", "00000000_1.pfm")) * read_pfm(ws.path("confidence", "00000000_2.pfm"))
    np.testing.assert_allclose(c, prod, atol=1e-6)
    assert ws.manifest("depth")["options"]["method"] == "gomvs"
    # A second run is a cache hit and leaves the files alone.
    before = ws.path("depth", "00000000.pfm").stat().st_mtime_ns
    assert invoke("-w", ws.root, "--weights", g / "gomvs_random.ckpt", "--views", "0", "--num-views", 3,
                  "--device", "cpu").exit_code == 0
    assert ws.path("depth", "00000000.pfm").stat().st_mtime_ns == before


@pytest.mark.parametrize("fields", [2, 3, 4])
def test_depth_values_are_the_release_loaders(tmp_path, fields):
    """depth_values() = general_eval's float32 arange from line 11's own numbers (the float64 list
    rounded differs in the last value for ~97 % of random ranges, which moves the cascade's range)."""
    from golden_scene import official_cam

    rng = np.random.default_rng(fields)
    differ = 0
    for k in range(40):
        dmin, dint = float(rng.uniform(0.1, 1000)), float(rng.uniform(1e-3, 10))
        num = int(rng.choice([128, 192, 256]))
        cam = Camera(np.eye(4), np.diag([100.0, 100.0, 1.0]), dmin, dint,
                     num if fields >= 3 else None, dmin + num * dint if fields == 4 else None)
        write_cam(tmp_path / f"{k}.txt", cam)
        scale = 1.06 if k % 2 else 1.0
        expect = official_cam(tmp_path / f"{k}.txt", interval_scale=scale)[2]
        got = depth_stage.depth_values(read_cam(tmp_path / f"{k}.txt"), scale)
        assert got.dtype == np.float32 and np.array_equal(got, expect), (k, dmin, dint)
        eff = (dint if fields == 2 else (dmin + num * dint - dmin) / 192) * scale
        rounded = np.arange(dmin, eff * 191.5 + dmin, eff, dtype=np.float64).astype(np.float32)
        differ += not np.array_equal(rounded, expect)
    assert differ > 0  # the test can tell the two constructions apart


def test_normal_map_at_another_resolution_reaches_the_network_as_stored(shared_dir, tmp_path):
    """The release's loader resizes the normal map from its file's resolution straight to each stage
    (bilinear, once): the sample carries it at that resolution and the backend hands that to the model."""
    import torch.nn.functional as F
    from golden_scene import write_normal_npy

    from pipelines.depth.gomvs_net import backend as gomvs_backend

    g, inp, _ = golden(shared_dir)
    ws = build_workspace(tmp_path / "ws", inp, with_normal=False)
    big = F.interpolate(torch.from_numpy(inp["normal"])[None], size=(512, 640), mode="bilinear",
                        align_corners=False)[0].numpy()
    write_normal_npy(ws.path("normals", "00000000.npy"), big)
    conf = depth_stage.DepthConf(weights=str(g / "gomvs_random.ckpt"), views=[0], num_views=3, device="cpu")
    plan = depth_stage.plan_views(ws, conf)[0][0]
    sample = depth_stage.prepare_sample(ws, plan, conf, torch.device("cpu"))
    assert np.array_equal(sample["normal_native"].numpy(), big)  # exact: float64 (n + 1) / 2 on disk
    assert tuple(sample["normal"].shape) == (3, 256, 320)
    seen = []
    be = gomvs_backend.GomvsBackend(conf, torch.device("cpu"))

    def fake_model(imgs, proj, dv, normal, normal_fn=None):
        seen.append(normal)
        z = torch.zeros(1, 256, 320)
        return {"depth": z, **{f"stage{k}": {"photometric_confidence": z} for k in (1, 2, 3)}}

    be.model = fake_model
    be(sample)
    assert seen[0].shape == (1, 3, 512, 640) and torch.equal(seen[0][0], sample["normal_native"])
    # Padded to a multiple of 32 (77 rows): the map is resized to the image and padded with it instead.
    small = replace(conf, max_size=(96, 77))
    s2 = depth_stage.prepare_sample(ws, plan, small, torch.device("cpu"))
    assert s2["normal_native"] is None and tuple(s2["normal"].shape) == (3, 96, 96)



@pytest.mark.parametrize("native", ["0", "1"])
def test_bf16_on_a_cpu_without_bf16_hardware_runs_float32(shared_dir, native, monkeypatch, caplog):
    """--precision bf16 on a CPU where oneDNN has no bf16 (GOMVS_CPU_BF16 stands in for the CPU):
    the network runs float32 and the log says so; with bf16 hardware it runs bf16."""
    from pipelines.depth.gomvs_net import backend as gomvs_backend

    monkeypatch.setenv("GOMVS_CPU_BF16", native)
    g, _, _ = golden(shared_dir)
    conf = depth_stage.DepthConf(weights=str(g / "gomvs_random.ckpt"), precision="bf16", device="cpu")
    with caplog.at_level("INFO", logger="gomvs"):
        be = gomvs_backend.GomvsBackend(conf, torch.device("cpu"))
    want = torch.bfloat16 if native == "1" else torch.float32
    assert be.model.cost_regularization[0].conv9.conv3d.weight.dtype == want
    assert be.model.feature.out1.weight.dtype == want
    assert ("no bf16 instructions" in caplog.text) == (native == "0")
    assert gomvs_backend.effective_precision("bf16", torch.device("cuda")) == "bf16"  # GPUs decide for themselves


def test_bf16_that_runs_as_float32_has_its_own_key(monkeypatch, tmp_path):
    """Maps that `--precision bf16` makes as float32 (no bf16 hardware) are not the maps bf16 makes where
    it is native: the two must not share a cache key; fp32 and a GPU's bf16 keep theirs."""
    from pipelines.depth.options import options_of

    ckpt = tmp_path / "w.ckpt"
    ckpt.write_bytes(b"weights")
    keys = {}
    for native in ("0", "1"):
        monkeypatch.setenv("GOMVS_CPU_BF16", native)
        for prec, dev in (("bf16", "cpu"), ("fp32", "cpu"), ("bf16", "cuda")):
            keys[native, prec, dev] = options_of(depth_stage.DepthConf(weights=str(ckpt), precision=prec, device=dev),
                                                 "gomvs")
    assert keys["0", "bf16", "cpu"] != keys["1", "bf16", "cpu"] and keys["0", "bf16", "cpu"]["cpu_bf16"] is False
    assert "cpu_bf16" not in keys["1", "bf16", "cpu"]  # where bf16 is native the key is as it always was
    assert keys["0", "fp32", "cpu"] == keys["1", "fp32", "cpu"] and keys["0", "bf16", "cuda"] == keys["1", "bf16", "cuda"]


@pytest.mark.parametrize("cuda", [False, True])
def test_bf16_key_on_auto_follows_the_device_it_resolves_to(monkeypatch, tmp_path, cuda):
    """--device auto keys as the device it resolves to (stage.resolve_device): on a CUDA machine whose
    CPU has no bf16, the GPU's bf16 maps keep the GPU's key (before: keyed as the CPU's float32)."""
    import torch

    from pipelines.depth.options import options_of

    ckpt = tmp_path / "w.ckpt"
    ckpt.write_bytes(b"weights")
    monkeypatch.setenv("GOMVS_CPU_BF16", "0")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: cuda)

    def key(dev):
        return options_of(depth_stage.DepthConf(weights=str(ckpt), precision="bf16", device=dev), "gomvs")

    assert key("auto") == key("cuda" if cuda else "cpu")
    assert ("cpu_bf16" in key("auto")) is not cuda


def _small_ws(tmp_path, inp, **kw):
    """The golden scene; the tests below shrink it with max_size so the runs stay cheap."""
    return build_workspace(tmp_path / "ws", inp, **kw)


def test_missing_normal_falls_back_and_says_so(shared_dir, tmp_path, caplog):
    g, inp, _ = golden(shared_dir)
    ws = _small_ws(tmp_path, inp, with_normal=False)
    conf = depth_stage.DepthConf(weights=str(g / "gomvs_random.ckpt"), views=[0], num_views=3, max_size=(96, 77),
                                 device="cpu")
    with caplog.at_level("WARNING", logger="gomvs"):
        m = depth_stage.run(ws, conf).manifest
    assert "no normal map" in caplog.text
    assert m["views_without_normals"] == [0]
    d = read_pfm(ws.path("depth", "00000000.pfm"))
    # 320x256 -> 96x77 (aspect kept), padded to 96x96 inside and cropped back.
    assert d.shape == (77, 96) and np.isfinite(d).all() and (d > 0).mean() > 0.99


def test_view_without_sources_is_skipped(shared_dir, tmp_path):
    g, inp, _ = golden(shared_dir)
    ws = _small_ws(tmp_path, inp, pairs={0: [(1, 1.0), (2, 1.0)], 1: [], 2: [(0, 1.0)]})
    conf = depth_stage.DepthConf(weights=str(g / "gomvs_random.ckpt"), views=[0, 1], num_views=3,
                                 max_size=(64, 64), device="cpu")
    m = depth_stage.run(ws, conf).manifest
    assert m["skipped_views"] == [1] and m["views"] == [0]
    assert ws.path("depth", "00000000.pfm").exists() and not ws.path("depth", "00000001.pfm").exists()


def test_nan_cam_fails_before_any_work(shared_dir, tmp_path):
    g, inp, _ = golden(shared_dir)
    ws = _small_ws(tmp_path, inp)
    p = ws.cam_path(2)
    lines = p.read_text().splitlines()
    k = lines.index("intrinsic") + 1
    lines[k] = "nan " + " ".join(lines[k].split()[1:])
    p.write_text("\n".join(lines) + "\n")
    forget_file_records(ws.root, "sfm")  # the cam reader's own check, not the manifest's records
    r = invoke("-w", ws.root, "--weights", g / "gomvs_random.ckpt", "--views", "0", "--device", "cpu")
    assert r.exit_code == 1 and r.output.count("\n") == 1
    assert "00000002_cam.txt" in r.output and "NaN" in r.output
    assert not ws.path("depth").exists()


def test_image_size_not_matching_K(shared_dir, tmp_path):
    g, inp, _ = golden(shared_dir)
    ws = _small_ws(tmp_path, inp)
    # A 4x smaller image next to the full-resolution K: principal point far outside.
    img = np.zeros((64, 80, 3), np.uint8)
    write_image(ws.image_path(1), img)
    forget_file_records(ws.root, "sfm")  # the size check's own message, not the manifest's records
    with pytest.raises(GomvsError, match="principal point"):
        depth_stage.run(ws, depth_stage.DepthConf(weights=str(g / "gomvs_random.ckpt"), views=[0], device="cpu"))
    assert not ws.path("depth").exists()


def test_missing_sfm_and_classic_fallback_messages(shared_dir, tmp_path):
    ws = Workspace(tmp_path / "empty")
    r = invoke("-w", ws.root, "--device", "cpu")
    assert r.exit_code == 1 and "error:" in r.output and r.output.count("\n") == 1
    g, inp, _ = golden(shared_dir)
    ws = _small_ws(tmp_path, inp)
    r = invoke("-w", ws.root, "--method", "gomvs", "--device", "cpu")
    assert r.exit_code == 1 and "--weights" in r.output
    r = invoke("-w", ws.root, "--weights", tmp_path / "nope.ckpt", "--device", "cpu")
    assert r.exit_code == 1 and "nope.ckpt" in r.output
    # A checkpoint with the wrong key set: one line naming the first mismatched key, nothing written.
    sd = torch.load(g / "gomvs_random.ckpt", map_location="cpu", weights_only=True)["model"]
    sd["feature.conv0.0.conv.weights"] = sd.pop("feature.conv0.0.conv.weight")
    torch.save({"model": sd}, tmp_path / "renamed.ckpt")
    r = invoke("-w", ws.root, "--weights", tmp_path / "renamed.ckpt", "--device", "cpu")
    assert r.exit_code == 1 and r.output.count("\n") == 1
    assert "missing key 'feature.conv0.0.conv.weight'" in r.output
    assert ws.key("depth") is None and not ws.path("depth").exists()


def test_method_options_from_the_cli(shared_dir, tmp_path):
    """`--option NAME=VALUE` reaches the training-free method and its cache key; a wrong name, type or
    form, or an option given to the network, is one line before anything is written."""
    g, inp, _ = golden(shared_dir)
    ws = _small_ws(tmp_path, inp)
    small = ("-w", ws.root, "--method", "classic-sweep", "--views", "0", "--num-views", 3, "--max-size", "96x77",
             "--device", "cpu", "--workers", 1)
    for bad, says in [(("--option", "nope=1"), "unknown method option(s) nope"),
                      (("--option", "pm_pixels=many"), "pm_pixels='many': expected an integer"),
                      (("--option", "pm_check=1"), "pm_check=1: expected true or false"),
                      (("--option", "windows=5"), "windows=5: expected a list"),
                      (("--option", "dilations=[1,2,4]"), "expected a list of lists"),
                      (("--option", "windows=[5,5]"), "one entry per stage"),
                      (("--option", "pm_pixels"), "expected NAME=VALUE")]:
        r = invoke(*small, *bad)
        assert r.exit_code == 1 and r.output.count("\n") == 1 and says in r.output, r.output
    r = invoke("-w", ws.root, "--weights", g / "gomvs_random.ckpt", "--option", "pm_pixels=30000", "--device", "cpu")
    assert r.exit_code == 1 and "not to the GoMVS network" in r.output
    assert ws.key("depth") is None and not ws.path("depth").exists()
    assert invoke(*small).exit_code == 0
    plain = ws.key("depth")
    assert invoke(*small, "--option", "ndepths=[24,8,4]").exit_code == 0
    assert ws.key("depth") != plain  # the option changed what is computed, so the cache re-keyed
    assert ws.manifest("depth")["method_options"] == {"ndepths": [24, 8, 4]}  # what was typed
    assert ws.manifest("depth")["options"]["classic"]["ndepths"] == [24, 8, 4]  # what it resolved to


def test_resume_keeps_finished_views(shared_dir, tmp_path, monkeypatch):
    g, inp, _ = golden(shared_dir)
    ws = _small_ws(tmp_path, inp)
    conf = depth_stage.DepthConf(weights=str(g / "gomvs_random.ckpt"), views=[0, 1], num_views=2,
                                 max_size=(64, 64), device="cpu")
    real = depth_stage.write_result
    calls = []

    def flaky(run, sample, result):
        calls.append(sample["view_id"])
        if sample["view_id"] == 1:
            raise KeyboardInterrupt
        real(run, sample, result)

    monkeypatch.setattr(depth_job, "write_result", flaky)
    with pytest.raises(KeyboardInterrupt):
        depth_stage.run(ws, conf)
    assert ws.key("depth") is None and not ws.path("depth").exists()  # nothing half-committed
    second = []
    monkeypatch.setattr(depth_job, "write_result", lambda run, s, r: (second.append(s["view_id"]), real(run, s, r)))
    m = depth_stage.run(ws, conf).manifest
    assert m["resumed_views"] == 1 and ws.path("depth", "00000001.pfm").exists()
    assert calls == [0, 1] and second == [1]  # view 0 was kept, not recomputed


def test_a_changed_classic_default_rekeys_the_depth_stage(monkeypatch):
    """The depth key holds the training-free method's resolved options, defaults included, so maps
    cached under an older default are not returned as a hit after the default changes."""
    from dataclasses import dataclass

    from pipelines.depth.classic import options as classic_options

    conf = depth_stage.DepthConf(method="classic")
    before = depth_stage.options_of(conf, "classic")
    assert before["classic"]["pm_reach"] == classic_options.ClassicConf().pm_reach
    assert "threads" not in before["classic"]  # how it is computed, not what

    @dataclass
    class Newer(classic_options.ClassicConf):
        pm_reach: int = classic_options.ClassicConf().pm_reach + 1

    monkeypatch.setattr(classic_options, "ClassicConf", Newer)
    after = depth_stage.options_of(conf, "classic")
    assert after != before and after["method_options"] == before["method_options"] == {}
    assert depth_stage.options_of(replace(conf, method="classic-sweep"), "classic-sweep")["classic"]["passes"] == 1


def test_options_the_method_does_not_read_share_one_depth_key():
    """Two runs that compute the same maps must hit one cache (the brief: an option that cannot change
    the results must not re-key); one option that is read must still re-key."""

    def key(method="classic", num_views=None, **options):
        conf = depth_stage.DepthConf(method=method, num_views=num_views, method_options=options)
        conf = replace(conf, num_views=depth_stage.views_per_sample(conf, method))
        return depth_stage.options_of(conf, method)

    # sources only sizes the sample: --num-views 5 fixes that size, and 9 views = 8 sources either way
    assert key(num_views=5) == key(num_views=5, sources=8)
    assert key(num_views=9) == key(sources=8)
    # the sweep takes all sources when sweep_sources is 0 or more than there are
    assert key(sweep_sources=0) == key() == key(sweep_sources=6)
    # no third pass: its options are not read; the one-pass sweep reads neither them nor sweep_sources
    assert key(recount="off") == key(recount="off", recount_views=4, recount_need=2)
    assert key("classic-sweep") == key("classic-sweep", recount_need=2, sweep_sources=2, recount="off")
    # how pass 2 treats the sources past the sweep's: unread without such sources (extra_reach: or
    # without "confirm" or PatchMatch)
    assert key(extra_vis="confirm", extra_margin=0.3) == key() != key(sources=8, extra_vis="confirm")
    assert key(sources=8, extra_reach=5) == key(sources=8) != key(sources=8, extra_vis="confirm", extra_reach=5)
    # typing a default is the default
    assert key(pm_reach=classic_default("pm_reach")) == key()
    # ...and what is read still re-keys
    assert key(recount_views=4) != key()
    assert key(sweep_sources=2) != key()
    assert key(sources=8) != key()
    assert key("classic-sweep", num_views=9) != key("classic-sweep")
    # the pm_max_cost gate with pm_check computes other maps since f9a93cf: maps cached before it re-key
    assert "pm_gate" in key(pm_max_cost=0.9, pm_check=True)["classic"]
    assert "pm_gate" not in key(pm_max_cost=0.9)["classic"] and "pm_gate" not in key(pm_check=True)["classic"]
    assert key(pm_max_cost=2.5) == key()  # from 2 up the gate is off


def test_the_default_training_free_key_is_pinned():
    """Every cached workspace of the default method is keyed by this: a new ClassicConf field (or a
    key change) that leaves the maps as they were must leave it as it is too. Change the pin only with
    a default that really computes something else (then every classic workspace recomputes)."""
    from pipelines.workspace import stage_key

    conf = depth_stage.DepthConf()
    conf = replace(conf, num_views=depth_stage.views_per_sample(conf, "classic"))
    key = stage_key("depth", depth_stage.options_of(conf, "classic"), {"sfm": "S", "normals": "N"})
    # session 9: var_floor_sigma 1 (the noise-relative ZNCC floor) computes other maps; 0 gives 12d3e89bea72,
    # the key of 4e9ddd0 (session 7's final main)
    assert key.startswith("00d59af2970f"), key


def classic_default(name: str):
    from pipelines.depth.classic.options import ClassicConf

    return getattr(ClassicConf(), name)
