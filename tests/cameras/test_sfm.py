"""`gomvs sfm`: view selection maths, SfM against ground truth, the cache, and bad input.

Everything goes through click's CliRunner on ``gomvs_cli.main.cli`` (exit code, one-line message),
on synthetic scenes rendered with exact cameras (pipelines.synth) and on the Middlebury temple.
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest
from click.testing import CliRunner
from helpers import ws_digest

from gomvs_cli.main import cli
from pipelines.cameras.view_selection import (
    SelectionConf,
    depth_ranges,
    pair_scores,
    select_pairs,
    track_pairs,
)
from pipelines.io import read_cam, read_pfm
from pipelines.workspace import Workspace

THREADS = "2"  # more than 1: test_same_cameras_at_one_and_two_threads compares these runs with one thread


# ----------------------------------------------------------------------------------------- helpers
def gomvs(*args: str):
    return CliRunner().invoke(cli, ["-q", *map(str, args)])


def sfm(images: Path, ws: Path, *extra: str):
    return gomvs("sfm", images, "-w", ws, "--threads", THREADS, *extra)



def one_error_line(result) -> str:
    assert result.exit_code != 0, result.output
    lines = [ln for ln in result.output.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), result.output
    return lines[0]


def umeyama(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Similarity (s, R, t) minimising |s R src + t - dst|^2 (Umeyama 1991)."""
    ms, md = src.mean(0), dst.mean(0)
    cov = (dst - md).T @ (src - ms) / len(src)
    U, D, Vt = np.linalg.svd(cov)
    E = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        E[2, 2] = -1
    R = U @ E @ Vt
    s = np.trace(np.diag(D) @ E) / ((src - ms) ** 2).sum(1).mean()
    return s, R, md - s * R @ ms


def pose_errors(est: list, gt: list, extent: float) -> tuple[float, float, float]:
    """Median rotation error (deg), median centre error (fraction of extent), scale est->gt, after
    aligning the camera centres with a similarity. est/gt: lists of (R world->cam, centre)."""
    C_e, C_g = np.array([c for _, c in est]), np.array([c for _, c in gt])
    s, Ra, ta = umeyama(C_e, C_g)
    cerr = np.linalg.norm((s * (Ra @ C_e.T)).T + ta - C_g, axis=1)
    rot = [np.degrees(np.arccos(np.clip((np.trace(Rg @ (Re @ Ra.T).T) - 1) / 2, -1, 1)))
           for (Re, _), (Rg, _) in zip(est, gt)]
    return float(np.median(rot)), float(np.median(cerr) / extent), s


def workspace_poses(ws: Path) -> tuple[list, list[str]]:
    w = Workspace(ws)
    names = json.loads(w.path("sfm", "names.json").read_text())
    cams = [w.camera(v) for v in w.view_ids()]
    return [(c.R, c.center) for c in cams], [names[f"{v:08d}"] for v in w.view_ids()]


def render(out: Path, views: int, size: tuple[int, int], seed: int) -> Path:
    from pipelines.synth import render_scene

    return render_scene(out, kind="object", views=views, size=size, seed=seed)


# ----------------------------------------------------------------------------------------- view selection
def test_track_pairs_match_brute_force():
    rng = np.random.default_rng(0)
    pts = rng.integers(0, 30, 200)
    views = rng.integers(0, 12, 200)
    keep = np.unique(np.stack([pts, views], 1), axis=0)  # one observation per (point, view)
    p, a, b = track_pairs(keep[:, 0], keep[:, 1])
    got = sorted(zip(p.tolist(), a.tolist(), b.tolist()))
    want = sorted((int(pp), int(x), int(y)) for pp in np.unique(keep[:, 0])
                  for x in keep[keep[:, 0] == pp, 1] for y in keep[keep[:, 0] == pp, 1] if x < y)
    assert got == want


def test_pair_scores_follow_the_colmap2mvsnet_kernel():
    # Point at the origin; view 0 on +z; view 1 at 5 deg, view 2 at 15 deg, view 3 at 2 deg from view 0.
    ang = np.radians([0.0, 5.0, 15.0, 2.0])
    centers = np.stack([np.sin(ang), np.zeros(4), np.cos(ang)], 1) * 10
    points = np.zeros((1, 3))
    s = pair_scores(centers, points, np.zeros(4, int), np.arange(4), SelectionConf())
    assert s[0, 1] == pytest.approx(1.0)                                   # theta = theta0
    assert s[0, 2] == pytest.approx(np.exp(-(15 - 5) ** 2 / (2 * 10**2)))  # above: sigma2 = 10
    assert s[0, 3] == pytest.approx(np.exp(-(2 - 5) ** 2 / (2 * 1**2)))    # below: sigma1 = 1
    assert s[1, 2] == pytest.approx(np.exp(-(10 - 5) ** 2 / (2 * 10**2)))
    assert np.allclose(s, s.T) and np.all(np.diag(s) == 0)
    pairs = select_pairs(s, [10, 11, 12, 13], num_src=2)
    assert [v for v, _ in pairs[10]] == [11, 12]  # best first, ids mapped


def test_pair_scores_in_chunks_equal_one_pass_and_a_brute_force_sum():
    # Long, uneven tracks (as a many-view model has), observations shuffled: any chunk size must give
    # the one-pass matrix to the last bit, and that matrix the kernel summed pair by pair.
    rng = np.random.default_rng(3)
    centers, points = rng.normal(size=(15, 3)) * 5, rng.normal(size=(40, 3))
    obs = np.array([(p, v) for p in range(40) for v in rng.choice(15, rng.integers(1, 16), replace=False)])
    obs = obs[rng.permutation(len(obs))]
    whole = pair_scores(centers, points, obs[:, 0], obs[:, 1], chunk=10**9)
    for chunk in (1, 7, 50, 333):
        assert np.array_equal(pair_scores(centers, points, obs[:, 0], obs[:, 1], chunk=chunk), whole)
    brute = np.zeros((15, 15))
    for p in range(40):
        seen = sorted(obs[obs[:, 0] == p, 1])
        for i, a in enumerate(seen):
            for b in seen[i + 1:]:
                ra, rb = centers[a] - points[p], centers[b] - points[p]
                theta = np.degrees(np.arccos(np.clip(ra @ rb / np.linalg.norm(ra) / np.linalg.norm(rb), -1,
                                                     1)))
                sigma = 1.0 if theta <= 5.0 else 10.0
                brute[a, b] += np.exp(-((theta - 5.0) ** 2) / (2 * sigma**2))
    assert np.allclose(whole, brute + brute.T, rtol=1e-12, atol=1e-12)


def test_depth_ranges_percentiles_and_margin():
    K = np.array([[100.0, 0, 50], [0, 100, 50], [0, 0, 1]])
    E = np.eye(4)
    z = np.linspace(2.0, 4.0, 101)
    pts = np.stack([np.zeros_like(z), np.zeros_like(z), z], 1)
    behind_or_outside = np.array([[0, 0, -3.0], [100.0, 0, 3.0]])  # not seen: must not count
    conf = SelectionConf(depth_percentiles=(0.0, 100.0), depth_margin=0.1)
    r = depth_ranges(K[None], E[None], np.array([[100, 100]]), np.concatenate([pts, behind_or_outside]), conf)
    assert r[0] == pytest.approx([2.0 * 0.9, 4.0 * 1.1])


# ----------------------------------------------------------------------------------------- small SfM run
@pytest.fixture(scope="module")
def small(tmp_path_factory):
    """10 views at 320x240 plus a truncated JPEG; one SfM run shared by the tests below."""
    root = tmp_path_factory.mktemp("sfm_small")
    scene = render(root / "scene", views=10, size=(320, 240), seed=1)
    photos = root / "photos"
    shutil.copytree(scene / "images", photos)
    ok, buf = cv2.imencode(".jpg", cv2.imread(str(scene / "images" / "00000000.png")))
    (photos / "zz_truncated.jpg").write_bytes(buf.tobytes()[: len(buf) // 2])
    ws = root / "ws"
    t0 = time.perf_counter()
    result = sfm(photos, ws)
    return {"scene": scene, "photos": photos, "ws": ws, "result": result, "seconds": time.perf_counter() - t0}


def test_small_scene_registers_all_and_skips_truncated(small):
    r = small["result"]
    assert r.exit_code == 0, r.output
    assert "zz_truncated.jpg" in r.output and "truncated" in r.output  # the warning names the file
    est, names = workspace_poses(small["ws"])
    assert sorted(names) == sorted(p.name for p in (small["scene"] / "images").glob("*.png"))
    gt = [read_cam(small["scene"] / "cams" / f"{Path(n).stem}_cam.txt") for n in names]
    extent = json.loads((small["scene"] / "gt" / "scene.json").read_text())["extent"]
    rot, cerr, _ = pose_errors(est, [(c.R, c.center) for c in gt], extent)
    assert rot < 0.5 and cerr < 0.01, (rot, cerr)
    w = Workspace(small["ws"])
    for v in w.view_ids():  # renamed images, K at their resolution, depth line per DESIGN
        img = cv2.imread(str(w.image_path(v)))
        cam = w.camera(v)
        assert w.image_path(v).name == f"{v:08d}.png"
        assert abs(cam.K[0, 2] - (img.shape[1] - 1) / 2) < 2 and abs(cam.K[1, 2] - (img.shape[0] - 1) / 2) < 2
        assert cam.depth_num == 192
        assert cam.depth_interval == pytest.approx((cam.depth_max - cam.depth_min) / 192)
        assert 1 <= len(w.pairs()[v]) <= 9


def test_cache_hit_and_partial_rerun(small):
    ws, photos = small["ws"], small["photos"]
    assert small["result"].exit_code == 0
    before = ws_digest(ws)
    t0 = time.perf_counter()
    r = sfm(photos, ws)
    hit = time.perf_counter() - t0
    assert r.exit_code == 0 and ws_digest(ws) == before
    assert hit < 0.05 * small["seconds"], (hit, small["seconds"])
    # Selection option: only the selection reruns; cameras stay byte-identical.
    cams_before = {p.name: p.read_bytes() for p in (ws / "cams").iterdir()}
    r = sfm(photos, ws, "--num-src", "3")
    assert r.exit_code == 0, r.output
    m = Workspace(ws).manifest("sfm")
    assert m["reused_steps"] == ["features", "matches", "mapping", "undistort"]
    assert {p.name: p.read_bytes() for p in (ws / "cams").iterdir()} == cams_before
    assert all(len(s) == 3 for s in Workspace(ws).pairs().values())
    # Mapper option: features and matches are reused, mapping reruns.
    r = sfm(photos, ws, "--num-src", "3", "--mapper", "global")
    assert r.exit_code == 0, r.output
    assert Workspace(ws).manifest("sfm")["reused_steps"] == ["features", "matches"]
    assert len(Workspace(ws).view_ids()) == 10


# ----------------------------------------------------------------------------------------- bad input
def _noise_images(folder: Path, n: int) -> Path:
    folder.mkdir()
    for i in range(n):
        img = np.random.default_rng(100 + i).integers(0, 255, (240, 320, 3), dtype=np.uint8)
        cv2.imwrite(str(folder / f"noise_{i}.png"), cv2.GaussianBlur(img, (3, 3), 0))
    return folder


def test_bad_input_one_line_and_workspace_untouched(small, tmp_path):
    ws = small["ws"]
    assert small["result"].exit_code == 0
    before = ws_digest(ws)
    good = sorted(small["photos"].glob("*.png"))

    assert "not found" in one_error_line(sfm(tmp_path / "missing", ws))
    (tmp_path / "empty").mkdir()
    assert "no images" in one_error_line(sfm(tmp_path / "empty", ws))

    fake = tmp_path / "fake"
    fake.mkdir()
    for p in good[:3]:
        shutil.copy(p, fake)
    (fake / "notes.jpg").write_text("this is not a photo")
    assert "notes.jpg: not an image file" in one_error_line(sfm(fake, ws))

    few = tmp_path / "few"
    few.mkdir()
    shutil.copy(good[0], few)
    shutil.copy(small["photos"] / "zz_truncated.jpg", few)
    assert "1 readable image" in one_error_line(sfm(few, ws))

    single = tmp_path / "single"
    single.mkdir()
    shutil.copy(good[0], single)
    assert "only 1 image" in one_error_line(sfm(single, ws))

    assert "share" in one_error_line(sfm(_noise_images(tmp_path / "noise", 3), ws))

    assert ws_digest(ws) == before


def test_unwritable_workspace(small, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert "not writable" in one_error_line(sfm(small["photos"], blocker / "ws"))


# ----------------------------------------------------------------------------------------- accuracy
@pytest.mark.slow
def test_synthetic_16_views_640x480(tmp_path):
    scene = render(tmp_path / "scene", views=16, size=(640, 480), seed=0)
    r = sfm(scene / "images", tmp_path / "ws")
    assert r.exit_code == 0, r.output
    est, names = workspace_poses(tmp_path / "ws")
    assert len(names) == 16
    gt = [read_cam(scene / "cams" / f"{Path(n).stem}_cam.txt") for n in names]
    extent = json.loads((scene / "gt" / "scene.json").read_text())["extent"]
    rot, cerr, s = pose_errors(est, [(c.R, c.center) for c in gt], extent)
    assert rot < 0.2 and cerr < 0.005, (rot, cerr)
    # Every view's GT depth (in SfM units: divided by the similarity's scale) inside its range.
    w = Workspace(tmp_path / "ws")
    for v, n in zip(w.view_ids(), names):
        d = read_pfm(scene / "gt" / "depth" / f"{Path(n).stem}.pfm")
        d = d[d > 0] / s
        lo, hi = w.camera(v).depth_range()
        assert np.mean((d >= lo) & (d <= hi)) >= 0.99, (v, lo, hi, d.min(), d.max())


def _temple_dir(repo_dir: Path) -> Path:
    for d in (repo_dir / "examples" / "temple", repo_dir.parent / "shared" / "data" / "temple-sparse-ring"):
        if (d / "templeSR_par.txt").exists():
            return d
    pytest.skip("Middlebury temple data absent")


@pytest.mark.slow
def test_middlebury_temple_matches_published_cameras(repo_dir, tmp_path):
    """All 16 views register; centres within 0.5 % of the ring's extent.

    Rotation bound: the published cameras are not consistent with the images to 0.2 degrees. Bundle
    adjustment started *at* the published poses (published K held fixed) settles 0.5 degrees away
    from them, at a lower reprojection error (0.21 vs 0.36 px), and with unknown intrinsics the
    principal point (published 302, 247 vs the image centre) alone is a 0.7 degree offset. The bound
    here is therefore 1.5 degrees; the 0.2 degree bound is checked on the synthetic scene, whose
    cameras are exact.
    """
    temple = _temple_dir(repo_dir)
    r = sfm(temple / "images", tmp_path / "ws")
    assert r.exit_code == 0, r.output
    est, names = workspace_poses(tmp_path / "ws")
    assert len(names) == 16
    published = {}
    for line in (temple / "templeSR_par.txt").read_text().splitlines()[1:]:
        w = line.split()
        if len(w) == 22:
            v = np.array(w[1:], float)
            R, t = v[9:18].reshape(3, 3), v[18:21]
            published[w[0]] = (R, -R.T @ t)
    gt = [published[n] for n in names]
    C = np.array([c for _, c in gt])
    extent = float(np.linalg.norm(C.max(0) - C.min(0)))
    rot, cerr, _ = pose_errors(est, gt, extent)
    assert cerr < 0.005 and rot < 1.5, (rot, cerr)


# ----------------------------------------------------------------------------------------- EXIF, options
def _jpeg_with_exif_focal(path: Path, img: np.ndarray, f35: int) -> None:
    """A JPEG whose EXIF says FocalLengthIn35mmFilm = f35 (hand-made APP1: IFD0 -> Exif IFD)."""
    import struct

    exif_ifd_at = 8 + 2 + 12 + 4
    ifd0 = struct.pack("<H", 1) + struct.pack("<HHII", 0x8769, 4, 1, exif_ifd_at) + struct.pack("<I", 0)
    exif = struct.pack("<H", 1) + struct.pack("<HHIHH", 0xA405, 3, 1, f35, 0) + struct.pack("<I", 0)
    body = b"Exif\x00\x00" + b"II*\x00" + struct.pack("<I", 8) + ifd0 + exif
    ok, buf = cv2.imencode(".jpg", img)
    jpg = buf.tobytes()
    path.write_bytes(jpg[:2] + b"\xff\xe1" + struct.pack(">H", len(body) + 2) + body + jpg[2:])


def test_exif_focal_length_becomes_the_prior(tmp_path):
    from pipelines.cameras.colmap_worker import run_isolated

    img = cv2.GaussianBlur(np.random.default_rng(0).integers(0, 255, (240, 320, 3), dtype=np.uint8), (3, 3),
                           0)
    _jpeg_with_exif_focal(tmp_path / "exif.jpg", img, 50)
    cv2.imwrite(str(tmp_path / "plain.jpg"), img)
    common = dict(image_dir=str(tmp_path), camera_model="SIMPLE_RADIAL", camera_mode="single",
                  intrinsics=None,
                  max_features=500, peak_threshold=0.002, max_image_size=3200, num_threads=1, seed=0)
    out = run_isolated("features_job", tmp_path / "log.txt", database=str(tmp_path / "a.db"),
                       image_names=["exif.jpg"], **common)
    assert out["cameras_with_focal_prior"] == 1
    out = run_isolated("features_job", tmp_path / "log.txt", database=str(tmp_path / "b.db"),
                       image_names=["plain.jpg"], **common)
    assert out["cameras_with_focal_prior"] == 0
    import pycolmap

    db = pycolmap.Database.open(str(tmp_path / "a.db"))
    f = db.read_all_cameras()[0].params[0]
    db.close()
    # 35 mm equivalent focal -> pixels by the frame diagonals (43.27 mm for 36x24 mm film).
    assert f == pytest.approx(50 / np.hypot(36, 24) * np.hypot(320, 240), rel=0.01)
    assert "Features:" in (tmp_path / "log.txt").read_text()  # COLMAP's log landed in the file


def test_bad_options_are_one_line(small, tmp_path):
    assert "not a COLMAP camera model" in one_error_line(sfm(small["photos"], tmp_path / "ws",
                                                             "--camera-model", "FOO"))
    assert "--intrinsics" in one_error_line(sfm(small["photos"], tmp_path / "ws", "--intrinsics", "1,2,3"))
    assert not (tmp_path / "ws").exists()


def test_given_camera_refined_on_request(small, tmp_path):
    """--refine-intrinsics: the given camera (here 5 % too long) is the start, bundle adjustment moves
    its focal length to the images' (within 1 % of the truth; square pixels: fx and fy scaled together),
    the principal point stays as given, and the manifest record says given and final. On a photo
    set (wide parallax) that is one mapping and one adjustment. Without --intrinsics: one line."""
    from pipelines.cameras.mapping import mapping_job

    assert small["result"].exit_code == 0
    K = read_cam(small["scene"] / "cams" / "00000000_cam.txt").K
    db = tmp_path / "database.db"
    shutil.copy2(small["ws"] / "sfm" / "database.db", db)
    d = pycolmap.Database.open(str(db))
    for c in d.read_all_cameras():  # what --intrinsics writes: a PINHOLE prior (COLMAP's centres at .5)
        c.model, c.has_prior_focal_length = pycolmap.CameraModelId.PINHOLE, True
        c.params = [1.05 * K[0, 0], 1.05 * K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5]
        d.update_camera(c)
    d.close()
    info = mapping_job(str(db), str(small["photos"]), str(tmp_path / "sparse"), "incremental", True, 1, 0,
                       refine="focal")
    cam = info["camera"]
    assert cam["refine"] == "focal" and cam["given"][0] == pytest.approx([1.05 * K[0, 0], 1.05 * K[1, 1],
                                                                           K[0, 2], K[1, 2]], abs=1e-3)
    fx, fy, cx, cy = cam["final"][0]
    assert abs(fx / K[0, 0] - 1) < 0.01 and fy / fx == pytest.approx(K[1, 1] / K[0, 0], rel=1e-6), cam
    assert (cx, cy) == pytest.approx((K[0, 2], K[1, 2]), abs=1e-3) and cam["focal_ratio"] < 0.97
    rec = pycolmap.Reconstruction(str(tmp_path / "sparse"))
    assert next(iter(rec.cameras.values())).params[0] == pytest.approx(fx, abs=1e-3)  # what was written
    assert "--intrinsics" in one_error_line(sfm(small["photos"], tmp_path / "ws", "--refine-intrinsics"))
    assert "--intrinsics" in one_error_line(gomvs("reconstruct", small["photos"], "-w", tmp_path / "ws2",
                                                  "--refine-intrinsics"))
    assert "--refine-intrinsics" in one_error_line(sfm(small["photos"], tmp_path / "ws", "--intrinsics",
                                                       "300,300,160,120", "--refine-principal-point"))


def test_retrieval_pairs_find_true_neighbours(small):
    """Retrieval (the matcher for large sets) on the small run's database: most proposed pairs are
    real neighbours, i.e. score at least 0.3 of the view's best source in the GT pair file. A hard
    bag of 256 words reached 0.4 here; VLAD 0.8."""
    from pipelines.cameras.colmap_worker import retrieval_pairs
    from pipelines.io import read_pair

    assert small["result"].exit_code == 0
    pairs = retrieval_pairs(str(small["ws"] / "sfm" / "database.db"), k=2, overlap=0, seed=0)
    gt = read_pair(small["scene"] / "pair.txt")

    def rel(a: int, b: int) -> float:
        return dict(gt[a]).get(b, 0.0) / gt[a][0][1]

    good = [max(rel(int(Path(a).stem), int(Path(b).stem)), rel(int(Path(b).stem), int(Path(a).stem)))
            for a, b in pairs]
    assert len(pairs) >= 10 and np.mean(np.array(good) >= 0.3) >= 0.7, (pairs, good)


def test_new_mapping_rules_remap_old_workspaces(monkeypatch, tmp_path):
    """The mapping rules (mapping.focal_starts and after) are in the mapping step's key, not only in
    the stage's options: before, a workspace mapped by older rules reran the stage but reused its
    old mapping step. Features and matches stay reusable."""
    from pipelines.cameras import sfm, sfm_steps

    conf = sfm.SfmConf(images=tmp_path)
    old = sfm.step_keys(conf, "inputs", "single", "sequential")
    monkeypatch.setattr(sfm_steps, "FOCAL_STARTS_RULE", sfm.FOCAL_STARTS_RULE + ", a newer rule")
    new = sfm.step_keys(conf, "inputs", "single", "sequential")
    assert new["features"] == old["features"] and new["matches"] == old["matches"]
    assert new["mapping"] != old["mapping"] and new["undistort"] != old["undistort"]
    assert sfm._options(conf, "inputs", "single", "sequential")["focal_starts"] == sfm.FOCAL_STARTS_RULE
    # refining a given camera maps again (features and matches reused); holding it keeps the old keys
    known = sfm.SfmConf(images=tmp_path, intrinsics=(300.0, 300.0, 160.0, 120.0))
    held, refined = (sfm.step_keys(replace(known, refine_intrinsics=r), "inputs", "single", "sequential")
                     for r in ("none", "focal"))
    assert refined["matches"] == held["matches"] and refined["mapping"] != held["mapping"]
    assert "refine_intrinsics" not in sfm._options(known, "inputs", "single", "sequential")


def test_database_written_in_another_order_is_renumbered_by_name(small, tmp_path):
    """On several threads COLMAP writes each image to the database when its features are done, so the
    image ids (which the mapper's choices follow) change from run to run. Here each photo is extracted
    on its own (so each gets its own camera, frame and rig too), in reversed name order: renumbered
    (:func:`ids_in_name_order`), that database equals the one extracted in name order, row for row."""
    import sqlite3

    from pipelines.cameras.colmap_worker import features_job
    from pipelines.cameras.repeatable import ids_in_name_order

    names = sorted(p.name for p in small["photos"].iterdir() if p.suffix == ".png")[:4]

    def extract(order, renumber):
        db = tmp_path / f"{len(list(tmp_path.iterdir()))}.db"
        for name in order:
            features_job(str(db), str(small["photos"]), [name], "SIMPLE_RADIAL", "single", None, 256, 0.004,
                         3200, 1, 0)
        assert ids_in_name_order(str(db)) == renumber
        con = sqlite3.connect(db)
        rows = {t: con.execute(f"SELECT * FROM {t} ORDER BY 1, 2").fetchall()
                for t in ("images", "keypoints", "descriptors", "cameras", "frames", "frame_data", "rigs")}
        con.close()
        return rows

    ordered = extract(names, False)
    assert [r[1] for r in ordered["images"]] == names and len(ordered["cameras"]) == len(names)
    assert extract(names[::-1], True) == ordered


@pytest.fixture(scope="module")
def six(small, tmp_path_factory):
    """SfM of six of the small set's photos on 2 COLMAP threads, in a workspace no other test changes."""
    root = tmp_path_factory.mktemp("six")
    photos = root / "photos"
    photos.mkdir()
    for p in sorted(small["photos"].glob("*.png"))[:6]:
        shutil.copy2(p, photos / p.name)
    r = sfm(photos, root / "ws")
    assert r.exit_code == 0, r.output
    return {"photos": photos, "ws": root / "ws"}


def test_same_cameras_at_one_and_two_threads(six, tmp_path):
    """A run on 2 COLMAP threads and one on 1 give byte-identical cameras (before: image ids in the
    order threads finished, RANSAC per thread, mapping in thread order)."""
    r = gomvs("sfm", six["photos"], "-w", tmp_path / "ws", "--threads", "1")
    assert r.exit_code == 0, r.output
    cams = {p.name: p.read_bytes() for p in (six["ws"] / "cams").iterdir()}
    assert len(cams) == 6 and {p.name: p.read_bytes() for p in (tmp_path / "ws" / "cams").iterdir()} == cams
    # the two-thread run (THREADS) mapped on one (repeatable: up to SINGLE_THREAD_IMAGES images), as the
    # other did
    assert Workspace(six["ws"]).manifest("sfm")["steps"]["mapping"]["threads"] == 1


def test_mapping_warnings_survive_every_reuse(six, tmp_path):
    """A reused mapping step carries its record (sfm/mapping.json) into each new manifest: a warning
    it had (here a low-parallax one, written into the record as a warned video's would be) is said
    again, and kept in `warnings` and `steps.mapping.focal_starts`, after a second reuse too (before:
    the second lost it, as each manifest held only the steps that ran)."""
    ws = tmp_path / "ws"
    shutil.copytree(six["ws"], ws)
    record = json.loads((ws / "sfm" / "mapping.json").read_text())
    assert record["registered"] == 6 and record["focal_starts"] is None  # a photo set: no starts
    why = "low parallax (1.0 deg median ray angle; 0 of 9 image pairs with a fundamental matrix)"
    record["focal_starts"] = {"unreliable": why, "tried": []}
    (ws / "sfm" / "mapping.json").write_text(json.dumps(record))
    for size in (300, 280):
        r = sfm(six["photos"], ws, "--max-size", str(size))
        assert r.exit_code == 0 and why in " ".join(r.output.split()), r.output  # the console wraps lines
        m = Workspace(ws).manifest("sfm")
        assert m["reused_steps"] == ["features", "matches", "mapping"], m["reused_steps"]
        assert m["steps"]["mapping"]["focal_starts"]["unreliable"] == why and m["steps"]["mapping"]["reused"]
        assert any(why in w for w in m["warnings"]), m["warnings"]


def test_photo_set_with_half_unmatched_maps_once(small, tmp_path):
    """A wide-parallax photo set where only half the photos can register (here the pairs of the other
    half deleted from the small run's database: unrelated photos) is mapped once: the 2-degree round
    is for weak-parallax models only (before: a second full mapping plus the focal starts)."""
    from pipelines.cameras.mapping import mapping_job

    assert small["result"].exit_code == 0
    db = tmp_path / "database.db"
    shutil.copy2(small["ws"] / "sfm" / "database.db", db)
    d = pycolmap.Database.open(str(db))
    left_out = {im.image_id for im in d.read_all_images() if int(Path(im.name).stem) % 2}
    for pair, _ in zip(*d.read_two_view_geometries()):
        a, b = pycolmap.pair_id_to_image_pair(pair)
        if a in left_out or b in left_out:
            d.delete_two_view_geometry(a, b)
    d.close()
    info = mapping_job(str(db), str(small["photos"]), str(tmp_path / "sparse"), "incremental", False, 1, 0)
    assert info["registered"] == 10 - len(left_out) == 5 and info["focal_starts"] is None, info
    assert not info["low_first_angle"], info


def test_repeatable_is_in_the_step_keys_and_off_keeps_the_old_feature_and_match_keys(tmp_path):
    """``repeatable`` changes what features, matching and mapping write, so it is in their keys (an
    old workspace is mapped again); --no-repeatable gives the feature and match keys of the code
    before it (not the mapping's: the focal-start rule in that key changed in the same session)."""
    from pipelines.cameras import sfm

    on = sfm.SfmConf(images=tmp_path)
    off = replace(on, repeatable=False)
    k_on, k_off = (sfm.step_keys(c, "inputs", "single", "exhaustive") for c in (on, off))
    assert all(k_on[s] != k_off[s] for s in ("features", "matches", "mapping", "undistort"))
    assert "repeatable" not in sfm._options(off, "inputs", "single", "exhaustive")
    assert sfm._options(on, "inputs", "single", "exhaustive")["repeatable"] is True
    # the keys before the option: the same recipe without the rule strings
    from pipelines.cameras.sfm_steps import _h as h

    feat = h("features", "inputs", on.camera_model, "single", None, on.max_features, on.peak_threshold,
             on.max_image_size, on.seed)
    assert k_off["features"] == feat and k_off["matches"] == h("matches", feat, "exhaustive", on.overlap,
                                                                on.retrieval_k)
