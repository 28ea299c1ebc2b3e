"""Normals stage: closed form from depth, tiled merging, the Omnidata network, the stage and CLI."""

from __future__ import annotations

import math
import sys
import types

import numpy as np
import pytest
import torch
from scipy.ndimage import maximum_filter, minimum_filter

from pipelines import io
from pipelines.errors import GomvsError
from pipelines.normals import models as normal_models
from pipelines.normals.from_depth import normals_from_depth
from pipelines.normals.stage import NormalsConf, read_view_normal
from pipelines.normals.stage import run as run_stage
from pipelines.normals.tiling import (
    TileMosaic,
    TilingConf,
    predict_tiled,
    procrustes_rotation,
    tile_boxes,
    tile_starts,
)
from pipelines.workspace import Workspace


# ----------------------------------------------------------------------------- helpers
def analytic_scene(h: int = 96, w: int = 128):
    """Ray-cast floor, back wall, a slanted wall and a sphere from a camera at the origin.

    Returns depth [H,W], GT normals [3,H,W] (facing the camera), K, and a part id per pixel
    (0-2 planes, 3 sphere).
    """
    f = 1.1 * w
    K = np.array([[f, 0, w / 2 - 0.5], [0, f, h / 2 - 0.5], [0, 0, 1.0]])
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    r = np.stack([(xs - K[0, 2]) / f, (ys - K[1, 2]) / f, np.ones_like(xs)], -1)
    best = np.full((h, w), np.inf)
    nrm = np.zeros((h, w, 3))
    part = np.full((h, w), -1)
    slant = np.array([0.7, 0, -0.5]) / np.linalg.norm([0.7, 0, -0.5])
    for k, (n, c) in enumerate([(np.array([0, -1.0, 0]), -1.0), (np.array([0, 0, -1.0]), -6.0), (slant, -2.5)]):
        with np.errstate(divide="ignore", invalid="ignore"):
            t = c / (r @ n)  # plane n . X = c
        hit = (t > 0) & (t < best) & np.isfinite(t)
        best[hit], nrm[hit], part[hit] = t[hit], n, k
    centre, radius = np.array([0.3, 0.1, 3.2]), 0.8
    b, a = r @ centre, (r * r).sum(-1)
    disc = b * b - a * (centre @ centre - radius * radius)
    with np.errstate(invalid="ignore"):
        t = (b - np.sqrt(disc)) / a
    hit = (disc > 0) & (t > 0) & (t < best)
    best[hit], part[hit] = t[hit], 3
    nrm[hit] = ((r * t[..., None]) - centre)[hit] / radius
    nrm = np.where(((nrm * r).sum(-1) > 0)[..., None], -nrm, nrm)
    depth = np.where(np.isfinite(best), best, 0.0).astype(np.float32)
    return depth, nrm.transpose(2, 0, 1).astype(np.float32), K, part


def angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.degrees(np.arccos(np.clip((a * b).sum(0), -1, 1)))


def away_from_edges(part: np.ndarray, depth: np.ndarray, radius: int = 4) -> np.ndarray:
    """Pixels whose 9x9 footprint holds one surface part and no missing depth (no discontinuity)."""
    k = 2 * radius + 1
    same = maximum_filter(part, k) == minimum_filter(part, k)
    return same & (minimum_filter((depth > 0).astype(np.uint8), k) > 0)


def rotation(axis: torch.Tensor, deg: float) -> torch.Tensor:
    a = axis / axis.norm()
    Kx = torch.tensor([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    t = math.radians(deg)
    return torch.eye(3) + math.sin(t) * Kx + (1 - math.cos(t)) * Kx @ Kx


class RotatingStandIn:
    """Stand-in predictor: the "image" encodes the GT normals as (n+1)/2; each tile comes back
    under its own random rotation (up to ``max_deg``) plus Gaussian noise. The first call is the
    whole-image prediction (tiling.py makes it first, in its own call): noise only."""

    def __init__(self, max_deg: float = 20.0, noise: float = 0.03, seed: int = 0):
        # rotations from numpy's generator, noise from torch's: torch's randn of a large tensor takes a
        # CPU-dependent number of draws (vectorised on AVX-512, not on AVX2), which would give another
        # machine other rotations from the same seed
        self.rng = np.random.default_rng(seed)
        self.g = torch.Generator().manual_seed(seed)
        self.max_deg, self.noise, self.calls, self.shapes = max_deg, noise, 0, []

    def __call__(self, tiles: torch.Tensor) -> torch.Tensor:
        self.shapes.append(tuple(tiles.shape))
        n = tiles * 2 - 1
        out = []
        for t in n:
            axis, u = torch.from_numpy(self.rng.standard_normal(3).astype(np.float32)), float(self.rng.uniform())
            R = torch.eye(3) if self.calls == 0 else rotation(axis, self.max_deg * u)
            noise = self.noise * torch.randn(t.shape, generator=self.g) if self.noise else 0.0
            out.append((R @ t.reshape(3, -1)).reshape(t.shape) + noise)
        self.calls += 1
        return torch.stack(out)


# ----------------------------------------------------------------------------- normals from depth
def test_from_depth_analytic_scene():
    depth, gt, K, part = analytic_scene(96, 128)
    n = normals_from_depth(torch.from_numpy(depth)[None], torch.from_numpy(K).float()[None])[0].numpy()
    err = angle_deg(n, gt)
    ok = away_from_edges(part, depth)
    assert np.median(err[ok & (part < 3)]) < 1.0  # planes
    assert np.median(err[ok]) < 3.0  # overall, sphere included
    assert np.percentile(err[ok & (part == 3)], 90) < 3.0  # the curved part is close too, not just most planes
    # Unit length and facing the camera (n . ray < 0) wherever there is depth.
    assert np.allclose(np.linalg.norm(n, axis=0)[depth > 0], 1, atol=1e-4)
    assert ((n * io.pixel_rays(K, 96, 128)).sum(0)[depth > 0] < 0).all()
    # The optional depth-jump test keeps occlusion edges from mixing two surfaces.
    nj = normals_from_depth(torch.from_numpy(depth)[None], torch.from_numpy(K).float()[None],
                            max_depth_jump=0.05)[0].numpy()
    both = (depth > 0) & (np.abs(nj).sum(0) > 0)
    assert angle_deg(nj, gt)[both].mean() < 0.5 * err[both].mean()
    assert np.median(angle_deg(nj, gt)[ok & (part < 3)]) < 1.0


@pytest.mark.parametrize("kind", ["object", "room"])
def test_from_depth_synthetic_scenes(kind):
    synth = pytest.importorskip("pipelines.synth")
    scene = synth.make_scene(kind, 3, False)
    cams = synth.sample_cameras(scene, 1, (128, 96), 3)
    r = synth.render_views(scene, cams, (128, 96))
    depth, gt, part, planar = r["depth"][0], r["normals"][0], r["part"][0], r["planar"][0]
    n = normals_from_depth(torch.from_numpy(depth)[None], torch.from_numpy(cams[0].K).float()[None])[0].numpy()
    err = angle_deg(n, gt)
    ok = away_from_edges(part, depth)
    assert (planar & ok).sum() > 500 and np.median(err[planar & ok]) < 1.0
    assert np.median(err[ok]) < 3.0


def test_from_depth_independent_of_units_and_resolution():
    """The degeneracy test is unit-free: mm vs m, and a long focal length, give the same normals
    (the official absolute det < 1e-5 test would fall back to camera-facing normals in metres)."""
    depth, gt, K, part = analytic_scene(64, 96)
    d = torch.from_numpy(depth)[None]
    Kt = torch.from_numpy(K).float()[None]
    n_m = normals_from_depth(d, Kt)
    n_mm = normals_from_depth(d * 1000, Kt)
    n_km = normals_from_depth(d / 1000, Kt)
    assert torch.allclose(n_m, n_mm, atol=1e-4) and torch.allclose(n_m, n_km, atol=1e-4)
    ok = torch.from_numpy(away_from_edges(part, depth))
    assert np.median(angle_deg(n_km[0].numpy(), gt)[ok.numpy()]) < 1.0


def test_from_depth_holes_are_invalid_not_invented():
    depth, gt, K, part = analytic_scene(96, 128)
    holed = depth.copy()
    holed[30:50, 40:70] = 0  # a hole
    holed[70:72, :] = np.nan  # a NaN band
    holed[::7, ::5] = 0  # sparse dropouts: excluded from the fit, neighbours still fit
    valid = np.ones_like(depth, bool)
    valid[10:14, 100:110] = False  # "untrusted" through the mask
    n = normals_from_depth(torch.from_numpy(holed)[None], torch.from_numpy(K).float()[None],
                           valid=torch.from_numpy(valid)[None])[0].numpy()
    zero = np.abs(n).sum(0) == 0
    no_depth = ~(np.isfinite(holed) & (holed > 0)) | ~valid
    assert zero[no_depth].all()  # no normal where there is no depth
    assert zero[35:45, 50:60].all()
    # Elsewhere the fit ignores the holes: still accurate away from edges.
    ok = away_from_edges(part, depth) & ~zero & ~no_depth
    assert ok.sum() > 5000 and np.median(angle_deg(n, gt)[ok]) < 1.0
    # An isolated valid pixel inside a hole has too few neighbours: invalid.
    lone = holed.copy()
    lone[20:60, 20:60] = 0
    lone[40, 40] = depth[40, 40]
    n2 = normals_from_depth(torch.from_numpy(lone)[None], torch.from_numpy(K).float()[None])[0]
    assert float(n2[:, 40, 40].abs().sum()) == 0.0


def test_from_depth_batch_and_shapes():
    depth, _, K, _ = analytic_scene(48, 64)
    d = torch.from_numpy(np.stack([depth, depth * 2]))
    n = normals_from_depth(d, torch.from_numpy(K).float())  # [3,3] K broadcasts
    assert n.shape == (2, 3, 48, 64) and n.dtype == torch.float32
    assert torch.allclose(n[0], n[1], atol=1e-4)  # scale-invariant direction
    with pytest.raises(ValueError):
        normals_from_depth(d[0], torch.from_numpy(K).float())


# ----------------------------------------------------------------------------- tiling
def test_tile_grid_covers_any_size():
    for length, tile, ov in [(1000, 384, 192), (385, 384, 100), (384, 384, 0), (97, 32, 8)]:
        starts = tile_starts(length, tile, ov)
        assert starts[0] == 0 and starts[-1] + tile == length
        assert all(b - a <= tile - ov for a, b in zip(starts, starts[1:]))  # at least `ov` overlap
    assert len(tile_boxes(300, 420, 96, 48)) == len(tile_starts(300, 96, 48)) * len(tile_starts(420, 96, 48))


def test_procrustes_rotation_no_reflection():
    g = torch.Generator().manual_seed(1)
    src = torch.nn.functional.normalize(torch.randn(3, 500, generator=g), dim=0)
    R = rotation(torch.tensor([1.0, 2.0, -0.5]), 33.0)
    assert torch.allclose(procrustes_rotation(src, R @ src), R, atol=1e-5)
    mirror = torch.diag(torch.tensor([1.0, 1.0, -1.0]))
    Rm = procrustes_rotation(src, mirror @ src)
    assert abs(float(torch.linalg.det(Rm)) - 1) < 1e-5  # best proper rotation, never the mirror


def _seam_mask(h, w, s, ov):
    band = np.zeros((h, w), bool)
    for y in tile_starts(h, s, ov)[1:]:
        band[max(y - 2, 0):y + 3] = True
    for y in tile_starts(h, s, ov)[:-1]:
        band[y + s - 3:y + s + 2] = True
    for x in tile_starts(w, s, ov)[1:]:
        band[:, max(x - 2, 0):x + 3] = True
    for x in tile_starts(w, s, ov)[:-1]:
        band[:, x + s - 3:x + s + 2] = True
    return band


def test_merge_rotated_noisy_tiles():
    h, w, s, ov = 250, 330, 96, 48  # not multiples of anything: uneven grid
    _, gt, _, part = analytic_scene(h, w)
    image = torch.from_numpy((gt + 1) / 2)
    standin = RotatingStandIn(max_deg=20, noise=0.03)
    out = predict_tiled(image, standin, TilingConf(tile_size=s, overlap=ov, batch_size=5)).numpy()
    assert out.shape == (3, h, w)
    assert all(shape[1:] == (3, s, s) and shape[0] <= 5 for shape in standin.shapes)  # batched S x S tiles
    err = angle_deg(out, gt)
    assert np.median(err) < 2.0
    seams = _seam_mask(h, w, s, ov)
    assert err[seams].mean() < 1.5 * err[~seams].mean()  # no seams
    # Control: without the per-tile rotations the same tiles give a far worse map.
    ctrl = TileMosaic(h, w, s, ov, min_overlap=10**9)
    tiles = RotatingStandIn(max_deg=20, noise=0.03, seed=0)
    tiles(image[None, :, :s, :s])  # burn the "whole image" call
    for y, x in tile_boxes(h, w, s, ov):
        ctrl.add(tiles(image[None, :, y:y + s, x:x + s])[0], y, x)
    assert np.median(angle_deg(ctrl.result().numpy(), gt)) > 2 * np.median(err)


def test_merge_aligns_to_whole_image_prediction():
    """The final map takes the frame of the whole-image prediction, whatever the first tile's."""
    _, gt, _, _ = analytic_scene(150, 200)
    image = torch.from_numpy((gt + 1) / 2)
    standin = RotatingStandIn(max_deg=25, noise=0.0, seed=5)
    out = predict_tiled(image, standin, TilingConf(tile_size=64, overlap=32, batch_size=8)).numpy()
    assert np.median(angle_deg(out, gt)) < 1.0
    chain = RotatingStandIn(max_deg=25, noise=0.0, seed=5)
    chain.calls = 1  # no whole-image call here: every tile, the first included, is rotated
    raw = predict_tiled(image, chain, TilingConf(tile_size=64, overlap=32, batch_size=8, align_global=False)).numpy()
    assert np.median(angle_deg(raw, gt)) > 2.0  # the chain alone keeps the first tile's rotation


def test_image_smaller_than_one_tile():
    _, gt, _, _ = analytic_scene(40, 52)
    standin = RotatingStandIn(max_deg=10, noise=0.01)
    out = predict_tiled(torch.from_numpy((gt + 1) / 2), standin, TilingConf(tile_size=64, overlap=32)).numpy()
    assert out.shape == (3, 40, 52)  # output at the input size
    assert all(shape[1:] == (3, 64, 64) for shape in standin.shapes)  # the model only ever sees S x S
    assert np.median(angle_deg(out, gt)) < 3.0
    with pytest.raises(ValueError):
        predict_tiled(torch.zeros(3, 40, 52), standin, TilingConf(tile_size=64, overlap=64))


# ----------------------------------------------------------------------------- released normal maps
def test_dtu_released_normals_face_camera(shared_dir):
    scan = shared_dir / "data" / "dtu-scan24-crop384"
    if not scan.is_dir():
        pytest.skip("dtu-scan24-crop384 is absent")
    for v in range(10):
        n = read_view_normal(scan / "normals", v)
        assert n is not None and n.shape[0] == 3
        cam = io.read_cam(scan / "cams" / f"{v:08d}_cam.txt")
        img = io.read_image(next((scan / "images").glob(f"{v:08d}.*")))
        K = cam.scaled(n.shape[2] / img.shape[1], n.shape[1] / img.shape[0]).K
        valid = np.abs(n).sum(0) > 0
        facing = (n * io.pixel_rays(K, n.shape[1], n.shape[2])).sum(0) < 0
        assert valid.mean() > 0.9 and facing[valid].mean() > 0.9, f"view {v}"
        assert np.allclose(np.linalg.norm(n, axis=0)[valid], 1, atol=1e-4)


# ----------------------------------------------------------------------------- Omnidata network
@pytest.fixture(scope="module")
def omnidata_ckpt(tmp_path_factory):
    """A synthetic checkpoint with the released layout ({'state_dict': {'model.' + key}}) and random
    weights. Every tensor is a view into one shared random buffer, so the file is ~10 MB, not 490."""
    from pipelines.normals.omnidata import build

    model = build(device="meta")
    shapes = {k: v.shape for k, v in model.state_dict().items()}
    g = torch.Generator().manual_seed(0)
    base = torch.randn(max(math.prod(s) for s in shapes.values()) + 1000, generator=g) * 0.05
    sd, off = {}, 0
    for k, shp in shapes.items():
        n = math.prod(shp)
        o = off % 997
        sd[f"model.{k}"] = base[o:o + n].view(shp)
        off += 1
    path = tmp_path_factory.mktemp("ckpt") / "omnidata_dpt_normal_v2.ckpt"
    torch.save({"state_dict": sd, "epoch": 0}, path)
    return path, model


def test_omnidata_keys_match_reference(shared_dir, omnidata_ckpt):
    tsv = shared_dir / "reference" / "omnidata_state_dict.tsv"
    if not tsv.exists():
        pytest.skip("reference/omnidata_state_dict.tsv is absent")
    rows = [line.split("\t") for line in tsv.read_text().splitlines()[1:] if line.strip()]
    expected = {r[1]: tuple(int(x) for x in r[2].strip("[]").split(",") if x.strip()) for r in rows}
    _, model = omnidata_ckpt
    got = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    assert got == expected and len(got) == 368
    assert sum(v.numel() for v in model.state_dict().values()) == 123_147_051


@pytest.mark.slow
def test_omnidata_loads_and_runs_tiled_on_cpu(omnidata_ckpt):
    from pipelines.normals.omnidata import load_network

    path, _ = omnidata_ckpt
    m = normal_models.load_model("omnidata", path, torch.device("cpu"))
    assert m.tile_size == 384 and m.size_multiple == 32
    # Tiny tiles keep this CPU test fast (any multiple of 32 works; 384 is what the model was trained at).
    img = torch.rand(3, 40, 56)  # an uneven 2 x 3 grid of 32-pixel tiles
    out = predict_tiled(img, m.predict, TilingConf(tile_size=32, overlap=16, batch_size=3))
    assert out.shape == (3, 40, 56) and torch.isfinite(out).all()
    assert torch.allclose(out.norm(dim=0), torch.ones(40, 56), atol=1e-4)
    small = predict_tiled(torch.rand(3, 20, 24), m.predict, TilingConf(tile_size=32, overlap=16))
    assert small.shape == (3, 20, 24)  # smaller than one tile: upscaled, predicted, resized back
    assert m.fingerprint == normal_models.fingerprint(path)
    # A bare state_dict (the torch.hub mirror's format) loads too, with the file's weights.
    sd = torch.load(path, weights_only=True)["state_dict"]
    bare = path.with_name("bare.pth")
    torch.save({k[len("model."):]: v for k, v in sd.items()}, bare)
    netw = load_network(bare)
    assert torch.equal(netw.scratch.output_conv[4].weight, sd["model.scratch.output_conv.4.weight"])
    assert torch.equal(netw.pretrained.model.blocks[3].attn.qkv.bias, sd["model.pretrained.model.blocks.3.attn.qkv.bias"])


def test_omnidata_rejects_wrong_checkpoints(tmp_path, omnidata_ckpt):
    from pipelines.normals.omnidata import load_network

    path, _ = omnidata_ckpt
    sd = torch.load(path, weights_only=True)["state_dict"]
    other = tmp_path / "resnet.pth"
    torch.save({"conv1.weight": torch.zeros(64, 3, 7, 7), "fc.weight": torch.zeros(1000, 2048)}, other)
    with pytest.raises(GomvsError, match="not an Omnidata DPT-Hybrid normal checkpoint.*missing"):
        load_network(other)
    depth_model = tmp_path / "omnidata_dpt_depth_v2.ckpt"
    sd_depth = dict(sd)
    sd_depth["model.scratch.output_conv.4.weight"] = torch.zeros(1, 32, 1, 1)
    sd_depth["model.scratch.output_conv.4.bias"] = torch.zeros(1)
    torch.save({"state_dict": sd_depth}, depth_model)
    with pytest.raises(GomvsError, match="depth"):
        load_network(depth_model)
    garbage = tmp_path / "broken.ckpt"
    garbage.write_bytes(b"\x00not a checkpoint" * 10)
    with pytest.raises(GomvsError, match="not a readable torch checkpoint"):
        load_network(garbage)
    with pytest.raises(GomvsError, match="not found"):
        load_network(tmp_path / "missing.ckpt")
    with pytest.raises(GomvsError, match="needs --weights"):
        normal_models.load_model("omnidata", None, torch.device("cpu"))


# ----------------------------------------------------------------------------- the stage and CLI
def _workspace(tmp_path, views=2, h=72, w=96, with_depth=True):
    """A tiny workspace in the MVSNet layout: the analytic scene seen by identical cameras, the
    "photo" encoding the GT normals (so a stand-in model can read them back)."""
    depth, gt, K, part = analytic_scene(h, w)
    ws = Workspace(tmp_path / "ws")
    for v in range(views):
        io.write_image(ws.images_dir / f"{io.view_name(v)}.png", ((gt + 1) / 2 * 255).round().astype(np.uint8)
                       .transpose(1, 2, 0))
        io.write_cam(ws.cam_path(v), io.Camera(np.eye(4), K, 0.5, 0.05, 192, 10.1))
        if with_depth:
            # Depth at half resolution: the stage must scale K to it.
            io.write_pfm(ws.path("depth", f"{io.view_name(v)}.pfm"), depth[::2, ::2].copy())
    io.write_pair(ws.pair_path, {v: [((v + 1) % views, 1.0)] for v in range(views)})
    return ws, depth, gt, part


def test_stage_from_depth_cache_and_coarse(tmp_path):
    ws, depth, gt, part = _workspace(tmp_path)
    m = run_stage(ws, NormalsConf(source="depth")).manifest
    assert m["source"] == "depth" and m["maps"] == 2
    n = read_view_normal(ws.path("normals"), 1)
    assert n.shape == (3, 36, 48) and ws.path("normals", "00000001.png").exists()
    ok = away_from_edges(part[::2, ::2], depth[::2, ::2])
    assert np.median(angle_deg(n, gt[:, ::2, ::2])[ok]) < 2.0  # half-res depth with K scaled
    assert not run_stage(ws, NormalsConf(source="depth")).ran  # cache hit
    m2 = run_stage(ws, NormalsConf(source="coarse")).manifest
    assert m2["source"] == "coarse" and m2["maps"] == 0 and io.find_normal_file(ws.path("normals"), 0) is None
    # auto without weights = coarse (no churn with the depth stage).
    assert not run_stage(ws, NormalsConf()).ran


def test_stage_mono_with_registered_standin_model_and_resume(tmp_path, monkeypatch):
    """A new model is one loader in the registry; the stage tiles, orients, writes, resumes."""
    ws, _, gt, _ = _workspace(tmp_path, with_depth=False)
    calls = {"n": 0}

    def load(weights, device, precision, trust):
        def predict(tiles):
            calls["n"] += 1
            return -(tiles * 2 - 1)  # a model with the opposite sign convention: the stage must orient
        return normal_models.NormalModel("standin", 32, predict, normal_models.fingerprint(weights))

    mod = types.ModuleType("gomvs_test_standin_model")
    mod.load = load
    monkeypatch.setitem(sys.modules, mod.__name__, mod)
    monkeypatch.setitem(normal_models.MODELS, "standin", f"{mod.__name__}:load")
    weights = tmp_path / "standin.bin"
    weights.write_bytes(b"w")
    conf = NormalsConf(model="standin", weights=weights, tile_size=32, overlap=16, batch_size=4)
    m = run_stage(ws, conf).manifest
    assert m["source"] == "mono" and m["maps"] == 2 and m["options"]["model"] == "standin"
    n = read_view_normal(ws.path("normals"), 0)
    assert n.shape == gt.shape and np.median(angle_deg(n, gt)) < 2.0
    assert not run_stage(ws, conf).ran
    # Interrupted run: view 0 done, crash on view 1; the rerun keeps view 0 and finishes.
    conf2 = NormalsConf(model="standin", weights=weights, tile_size=32, overlap=8, batch_size=4)
    real = sys.modules["pipelines.normals.stage"].predict_tiled
    count = {"views": 0}

    def flaky(*a, **k):
        count["views"] += 1
        if count["views"] == 2:
            raise KeyboardInterrupt
        return real(*a, **k)

    monkeypatch.setattr("pipelines.normals.stage.predict_tiled", flaky)
    with pytest.raises(KeyboardInterrupt):
        run_stage(ws, conf2)
    assert ws.manifest("normals")["options"]["overlap"] == 16  # workspace as before
    monkeypatch.setattr("pipelines.normals.stage.predict_tiled", real)
    m3 = run_stage(ws, conf2).manifest
    assert m3["resumed_views"] == 1 and m3["maps"] == 2


def test_stage_imports_released_maps_unchanged(tmp_path):
    ws, _, gt, _ = _workspace(tmp_path, with_depth=False)
    released = tmp_path / "released"
    released.mkdir()
    for v in range(2):
        np.save(released / f"{v:06d}_normal.npy", ((gt + 1) / 2).astype(np.float32))
    m = run_stage(ws, NormalsConf(source="files", normals_dir=released)).manifest
    assert m["maps"] == 2
    assert (ws.path("normals", "00000001.npy").read_bytes() == (released / "000001_normal.npy").read_bytes())


def test_cli_normals(tmp_path, omnidata_ckpt):
    from click.testing import CliRunner

    from gomvs_cli.main import cli

    ws, _, _, _ = _workspace(tmp_path)
    runner = CliRunner()
    r = runner.invoke(cli, ["normals", "-w", str(ws.root), "--from", "depth", "--views", "0"])
    assert r.exit_code == 0, r.output
    assert io.find_normal_file(ws.path("normals"), 0) and not io.find_normal_file(ws.path("normals"), 1)
    before = ws.manifest("normals")
    bad = tmp_path / "wrong.pth"
    torch.save({"fc.weight": torch.zeros(2, 2)}, bad)
    r = runner.invoke(cli, ["normals", "-w", str(ws.root), "--weights", str(bad), "--tile-size", "64",
                            "--overlap", "32"])
    assert r.exit_code == 1 and "not an Omnidata DPT-Hybrid normal checkpoint" in r.output
    assert len(r.output.strip().splitlines()) == 1 and "Traceback" not in r.output
    assert ws.manifest("normals") == before  # a failed stage leaves the workspace as it was
    r = runner.invoke(cli, ["normals", "-w", str(ws.root), "--tile-size", "48", "--overlap", "16", "--weights",
                            str(omnidata_ckpt[0])])
    assert r.exit_code == 1 and "multiple of 32" in r.output
    r = runner.invoke(cli, ["normals", "-w", str(ws.root), "--overlap", "400"])
    assert r.exit_code == 1 and "--overlap" in r.output
