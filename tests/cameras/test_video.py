"""Cameras from video frames (issue 14.5): the depth scale after aligning SfM to the true cameras.

A forward-moving hand-held sequence constrains focal length and radial distortion badly (both
only scale the radial image flow). The check is the one a user of the depth maps cares about:
after a similarity alignment on the camera centres, SfM's sparse points must have the true depth
in every view (a 0.8x depth map is a scale error, whatever the reprojection error says).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest
from click.testing import CliRunner

from gomvs_cli.main import cli
from pipelines.cameras.colmap_worker import decide_distortion
from pipelines.io import read_cam, read_pfm


def umeyama(src, dst):
    """s, R, t minimising |dst - (s R src + t)|^2 (a similarity, with scale) over [N,3] sets."""
    ms, md = src.mean(0), dst.mean(0)
    U, D, Vt = np.linalg.svd((dst - md).T @ (src - ms) / len(src))
    E = np.eye(3)
    E[2, 2] = np.sign(np.linalg.det(U) * np.linalg.det(Vt))
    R = U @ E @ Vt
    s = np.trace(np.diag(D) @ E) / ((src - ms) ** 2).sum(1).mean()
    return s, R, md - s * R @ ms


def depth_scale(ws: Path, scene: Path, gt_depth) -> dict:
    """SfM's focal length / the true one, and per view the median of (SfM depth of a sparse point,
    scaled by the similarity that aligns SfM's camera centres on the true ones) / (true depth at the
    pixel where the view observed it): the scale the view's depth map will have. ``depth_gt_k``:
    the older measure (aligned point projected with the TRUE camera, depth compared there), which
    mixes a focal error into where it looks. ``gt_depth(stem)`` gives a true depth map (0 = none)."""
    rec = pycolmap.Reconstruction(str(ws / "sfm" / "sparse_raw"))  # keypoints in the photos' own pixels
    ims = sorted((rec.image(i) for i in rec.reg_image_ids()), key=lambda im: im.name)
    gt = [read_cam(scene / "cams" / f"{Path(im.name).stem}_cam.txt") for im in ims]
    s, R, t = umeyama(np.array([im.projection_center() for im in ims]), np.array([g.center for g in gt]))
    own, with_gt_k = [], []
    for im, g in zip(ims, gt):
        d = gt_depth(Path(im.name).stem)
        obs = [(p.xy, rec.points3D[p.point3D_id].xyz) for p in im.points2D if p.has_point3D()]
        xy, X = np.array([o[0] for o in obs]), np.array([o[1] for o in obs])
        T = im.cam_from_world()
        z = X @ np.asarray(T.rotation.matrix())[2] + np.asarray(T.translation)[2]
        # COLMAP: centres at .5
        u, v = np.round(xy[:, 0] - 0.5).astype(int), np.round(xy[:, 1] - 0.5).astype(int)
        ok = (u >= 0) & (v >= 0) & (u < d.shape[1]) & (v < d.shape[0])
        true = d[v[ok], u[ok]]
        own.append(np.median(s * z[ok][true > 0] / true[true > 0]) if (true > 0).any() else np.nan)
        pc = ((s * (R @ X.T)).T + t) @ g.extrinsic[:3, :3].T + g.extrinsic[:3, 3]
        uv = pc @ g.K.T
        u, v = np.round(uv[:, 0] / uv[:, 2]).astype(int), np.round(uv[:, 1] / uv[:, 2]).astype(int)
        ok = (pc[:, 2] > 0) & (u >= 0) & (v >= 0) & (u < d.shape[1]) & (v < d.shape[0])
        true = d[v[ok], u[ok]]
        with_gt_k.append(np.median(pc[ok, 2][true > 0] / true[true > 0]) if (true > 0).any() else np.nan)
    cam = rec.cameras[ims[0].camera_id]
    return {"views": np.array(own), "depth_gt_k": np.array(with_gt_k),
            "error": rec.compute_mean_reprojection_error(),
            "f_ratio": float(cam.params[cam.focal_length_idxs()[0]] / gt[0].K[0, 0]),
            "f_true": float(gt[0].K[0, 0]), "max_side": max(cam.width, cam.height)}


@pytest.fixture(scope="module")
def forward_walk(tmp_path_factory):
    """The straight walk on which COLMAP, left alone, made f 1.29x and every depth 0.68-0.81x:
    12 frames 400x300 of the object scene, seed 1 (little rotation: the hard case)."""
    from pipelines.synth import render_scene

    return render_scene(tmp_path_factory.mktemp("walk") / "scene", kind="object", views=12, size=(400, 300),
                        seed=1, path="forward", points=1000)


def _sfm(scene: Path, ws: Path, *extra: str) -> None:
    threads = [] if "--threads" in extra else ["--threads", "2"]
    r = CliRunner().invoke(cli, ["-q", "sfm", str(scene / "images"), "-w", str(ws), *threads,
                                 "--matcher", "sequential", "--overlap", "5", *extra])
    assert r.exit_code == 0, r.output


def test_forward_video_with_known_camera_keeps_the_depth_scale(forward_walk, tmp_path):
    """The forward walk, matched sequentially, with the camera given: every view's depth within 3 %
    after aligning the centres (conventions of undistortion, alignment and depth are right)."""
    K = read_cam(forward_walk / "cams" / "00000000_cam.txt").K
    _sfm(forward_walk, tmp_path / "ws", "--intrinsics", f"{K[0, 0]},{K[1, 1]},{K[0, 2]},{K[1, 2]}")
    m = depth_scale(tmp_path / "ws", forward_walk,
                    lambda stem: read_pfm(forward_walk / "gt" / "depth" / f"{stem}.pfm"))
    assert len(m["views"]) == 12
    assert np.all(np.abs(m["views"] - 1) < 0.03), m["views"]
    assert abs(m["f_ratio"] - 1) < 1e-6


@pytest.fixture(scope="module")
def walk_without_camera(forward_walk, tmp_path_factory):
    """`gomvs sfm` of the forward walk without its camera, on one COLMAP thread (deterministic)."""
    ws = tmp_path_factory.mktemp("walk-sfm") / "ws"
    _sfm(forward_walk, ws, "--threads", "1")
    return ws


def test_forward_video_without_camera_finds_focal_and_depth_scale(forward_walk, walk_without_camera):
    """The same walk WITHOUT the camera, on one COLMAP thread (deterministic). Before: mapping from
    COLMAP's start (f = 1.2 x 400 px) ended in a wrong model (f 1.29x, 0.615 px, depth 0.68-0.81x)
    that refining cannot leave, and on one thread so did every other focal start. Now the little
    parallax makes mapping also start from the focal length the image pairs' fundamental matrices
    give (self-calibration), held while mapping: the focal length within 3 % and every view's
    depth within 4 %."""
    m = depth_scale(walk_without_camera, forward_walk,
                    lambda stem: read_pfm(forward_walk / "gt" / "depth" / f"{stem}.pfm"))
    assert len(m["views"]) == 12
    assert abs(m["f_ratio"] - 1) < 0.03, m["f_ratio"]
    assert np.all(np.abs(m["views"] - 1) < 0.04), m["views"]
    mapping = json.loads((walk_without_camera / "sfm" / "manifest.json").read_text())["steps"]["mapping"]
    starts = mapping["focal_starts"]
    assert starts["parallax_deg"] < 16 and "calibrated" in [t["start"] for t in starts["tried"]], starts
    # 6 of its 33 pairs have a fundamental matrix: self-calibrated
    assert starts["unreliable"] is None, starts


def _slow_walk(tmp_path: Path, seed: int, kind: str = "object", travel: float = 0.08,
               right: bool = True) -> dict:
    """`gomvs sfm` (one COLMAP thread, no camera) of a walk of ``travel`` (8 %) of the distance (12 frames
    400x300): the focal length within 3 % and every view's depth within 4 % (with ``right=False``: that,
    or the low-parallax warning; a wrong model is never returned silently); the mapping record."""
    from pipelines.synth import render_scene

    scene = render_scene(tmp_path / "scene", kind=kind, views=12, size=(400, 300), seed=seed,
                         path=f"forward:travel={travel}", points=1000)
    _sfm(scene, tmp_path / "ws", "--threads", "1")
    m = depth_scale(tmp_path / "ws", scene, lambda stem: read_pfm(scene / "gt" / "depth" / f"{stem}.pfm"))
    manifest = json.loads((tmp_path / "ws" / "sfm" / "manifest.json").read_text())
    assert len(m["views"]) == 12
    good = abs(m["f_ratio"] - 1) < 0.03 and bool(np.all(np.abs(m["views"] - 1) < 0.04))
    assert good or (not right and manifest["warnings"]), (m["f_ratio"], m["views"], manifest["warnings"])
    # every pair of these walks is explained by a homography: the focal length comes from the starts, and
    # the user is told so unless the images rejected every other focal length a start reached
    starts = manifest["steps"]["mapping"]["focal_starts"]
    assert ("0 of" in (starts["unreliable"] or "")) != bool(starts["focal_decided"]), starts
    assert len(manifest["warnings"]) == bool(starts["unreliable"]), manifest["warnings"]
    assert all("--intrinsics" in w for w in manifest["warnings"]), manifest["warnings"]
    return manifest["steps"]["mapping"]


def test_slow_walk_leaves_the_wrong_model_through_the_principal_point(tmp_path):
    """Seed 1. Before: every focal start ended in one wrong model, f 1.15x, every depth 0.72-0.77x,
    0.315 px. The bundle adjustment with the principal point free, then held again, leaves it; the
    step must have been kept for >= 10 % less error."""
    escape = _slow_walk(tmp_path, 1)["focal_starts"]["principal_point_escape"]
    assert escape["kept"] and escape["error_after"] < 0.9 * escape["error_held"], escape


@pytest.mark.slow  # ~60 CPU-s: four mapping starts, then the 2-deg round
def test_slow_walk_without_a_first_pair_maps_at_a_low_first_angle(tmp_path, monkeypatch):
    """Seed 2. Before: no focal start found a first pair at COLMAP's 16 deg (nor does the true camera
    given): "SfM registered 0 of 12 images". Mapping again with the first pair's angle allowed down
    to 2 deg must register all 12 with the right focal length and depth. Whether the first round finds
    this walk's best pair is the CPU's (COLMAP halves 16 deg to 4 itself and the pair sits at that edge:
    session 8's machine, no; session 9's, yes, the 1.7 start at 4 deg), so the test hook
    (mapping.FIRST_ANGLE_ENV) puts the first round's angle out of reach (100 deg, halved to 25) and the
    2-deg round runs on every machine."""
    from pipelines.cameras.mapping import FIRST_ANGLE_ENV

    monkeypatch.setenv(FIRST_ANGLE_ENV, "100")
    mapping = _slow_walk(tmp_path, 2)  # asserts 12 frames, f within 3 %, every depth within 4 %
    assert mapping["first_angle_hook"] == 100.0 and mapping["low_first_angle"] is True, mapping
    assert mapping["registered"] == 12 and mapping["relaxed_retry"], mapping
    # no start found a first pair at the hook's angle
    assert mapping["focal_starts"]["tried_at_16_deg"] == [], mapping


@pytest.mark.slow
def test_slow_street_walk_drops_degenerate_models(tmp_path):
    """A street walk of 10 % of the distance, seed 3 (held out in session 7). Before: the only full
    model had f 0.17x the truth and every depth 0.12x (0.229 px), the 1.7 start's 5 frames no point.
    Models with a focal length no camera has, or no point, are now never chosen; with none left, the
    starts run again at a 2 deg first pair. Asserted: the degenerate models are recorded and not kept,
    and the model kept is right or warned about. Which structure the 2-deg round's starts reach is
    chaotic on this walk: on session 8's machine the 1.7 start found the right one (0.176 px); on
    session 9's (the same code and packages, another CPU) it reaches f 1.22x the truth, every depth 0.65x
    (0.221 px, 12 frames), where COLMAP's start has f 0.995x at 0.140 px but 11 frames; the low-parallax
    warning says so (0 of 33 pairs with a fundamental matrix)."""
    mapping = _slow_walk(tmp_path, 3, kind="street", travel=0.1, right=False)
    starts = mapping["focal_starts"]
    first = starts["tried_at_16_deg"]
    assert mapping["low_first_angle"] is True and any("implausible" in t for t in first), mapping
    assert not any("implausible" in t for t in starts["tried"] if t["start"] == starts["chosen"]), starts


def test_degenerate_models_are_named_and_never_kept():
    """implausible: a focal length outside 0.25-8x the longest side, no point or under 3 an image;
    never_degenerate raises one line naming why, both for a degenerate model kept and for every start
    degenerate."""
    from pipelines.cameras.refine import implausible, never_degenerate
    from pipelines.errors import GomvsError

    pycolmap.set_random_seed(1)
    o = pycolmap.SyntheticDatasetOptions()
    o.num_rigs, o.num_frames_per_rig, o.num_points3D = 1, 6, 100
    o.camera_params = [1000.0, 512.0, 384.0, 0.0]  # 1024x768: f 0.98x the side
    rec = pycolmap.synthesize_dataset(o)
    sides = {i: max(c.width, c.height) for i, c in rec.cameras.items()}
    assert implausible(rec, sides) is None and implausible(rec, {}) is None
    never_degenerate(rec, None, sides)
    for f, ok in ((0.24 * 1024, False), (0.26 * 1024, True), (7.9 * 1024, True), (8.1 * 1024, False)):
        wide = pycolmap.Reconstruction(rec)
        for c in wide.cameras.values():
            c.params = [f, 512.0, 384.0, 0.0]
        assert (implausible(wide, sides) is None) == ok, f
    with pytest.raises(GomvsError, match=r"only degenerate models \(the best: focal length 8.10x"):
        never_degenerate(wide, None, sides)
    empty = pycolmap.Reconstruction(rec)
    for i in list(empty.point3D_ids()):
        empty.delete_point3D(i)
    assert implausible(empty, sides) == "no 3D points"
    few = pycolmap.Reconstruction(rec)  # 6 images: 18 points needed (held-out street s14: 2 points, 8 frames)
    for i in list(few.point3D_ids())[17:]:
        few.delete_point3D(i)
    assert implausible(few, sides) == "17 3D points for 6 images"
    starts = {"tried": [{"start": 0.6, "registered": 12, "implausible": "focal length 0.18x the image side"}],
              "tried_at_16_deg": [{"start": 1.7, "registered": 5, "implausible": "no 3D points"}]}
    with pytest.raises(GomvsError, match="focal length 0.18x.*--intrinsics"):
        never_degenerate(None, starts, sides)
    never_degenerate(None, {"tried": []}, sides)  # no model at all: the caller's "no first pair" line


def test_models_the_image_pairs_contradict_are_degenerate():
    """disagrees: a focal length more than CALIBRATION_SPAN (2x) from the self-calibrated one (the pairs'
    fundamental matrices) is named; within it, or with no calibration, nothing. A held-out room walk
    (seed 8) kept COLMAP's model at 6.2x the true focal length (every depth 0.37x) against a
    calibration of 1.30x: now f 1.00x, depth 1.00x (bench_video --cases slow-room-s8)."""
    from pipelines.cameras.mapping import CALIBRATION_SPAN, disagrees

    pycolmap.set_random_seed(1)
    o = pycolmap.SyntheticDatasetOptions()
    o.num_rigs, o.num_frames_per_rig, o.num_points3D = 1, 4, 20
    o.camera_params = [1000.0, 512.0, 384.0, 0.0]
    rec = pycolmap.synthesize_dataset(o)
    cam = next(iter(rec.cameras))
    assert disagrees(rec, None) is None and disagrees(rec, {}) is None
    for ref, ok in ((1000.0, True), (1000 / 1.99, True), (1000 * 1.99, True), (1000 / 2.01, False),
                    (2010.0, False)):
        assert (disagrees(rec, {cam: ref}) is None) == ok, ref
    assert "fundamental matrices" in disagrees(rec, {cam: 1000 / 6.24}) and CALIBRATION_SPAN == 2.0


def test_unreliable_focal_length_is_named():
    """unreliable_focal: under 10 % of the verified pairs with a fundamental matrix (the slow walks:
    0 of 33; the straight walk, self-calibrated: 6 of 33) flags the focal length and depth scale;
    camera_warnings turns it, and a refined given camera moved over 10 %, into the warning lines."""
    from pipelines.cameras.mapping import unreliable_focal
    from pipelines.cameras.sfm import camera_warnings

    assert unreliable_focal(6.2, 6, 33) is None and unreliable_focal(3.0, 0, 0) is None
    why = unreliable_focal(1.7, 0, 33)
    assert "1.7 deg" in why and "0 of 33" in why and "may be wrong" in why
    assert unreliable_focal(2.0, 3, 33) is not None and unreliable_focal(2.0, 4, 33) is None
    assert camera_warnings({"focal_starts": {"unreliable": None}}) == []
    free = camera_warnings({"focal_starts": {"unreliable": why}})
    assert len(free) == 1 and "--intrinsics fx,fy,cx,cy" in free[0]
    cam = {"refine": "focal", "focal_ratio": 0.85, "given": [[400, 400, 200, 150]],
           "final": [[340, 340, 200, 150]]}
    both = camera_warnings({"focal_starts": {"unreliable": why}, "camera": cam})
    assert len(both) == 2 and "drop --refine-intrinsics" in both[0] and "-15.0 %" in both[1], both
    assert camera_warnings({"camera": {**cam, "focal_ratio": 0.95}}) == []
    assert camera_warnings({"camera": {**cam, "refine": "none"}}) == []


def test_low_parallax_warning_only_where_another_focal_length_explains_the_images():
    """rivals_rejected: on a walk whose pairs are all homographies, the warning is left out only when
    every model the starts reached at another focal length (2 % or more away, as many frames) has 1.5x
    the kept model's error or more, and there is one. The figures are the bench's: curved (right:
    a rival f 1.27x at 2.9x the error), slow-pan-s7 (wrong: a rival f 0.55x at 1.02x)."""
    from pipelines.cameras.refine import rivals_rejected

    class Model:  # what rivals_rejected reads of a pycolmap.Reconstruction
        def __init__(self, f, error, frames=12):
            self.cameras = {1: pycolmap.Camera(model="SIMPLE_RADIAL", width=400, height=300,
                                               params=[f, 200, 150, 0])}
            self.error, self.frames = error, frames

        def compute_mean_reprojection_error(self):
            return self.error

        def num_reg_images(self):
            return self.frames

    def tried(*rows):
        return {"tried": [{"start": i, "focal": f, "registered": n, "error": e,
                           **({"implausible": "x"} if bad else {})}
                          for i, (f, e, n, bad) in enumerate(rows)]}

    sizes = {1: 400}
    curved = tried((1.268 * 0.8, 0.566, 12, False), (0.8, 0.194, 12, False), (1.005 * 0.8, 0.195, 12, False))
    assert "1.27x the focal length at 2.9x the error" in rivals_rejected(Model(320, 0.194), curved, sizes)
    pan = tried((1.177 * 0.8, 0.348, 12, False), (0.653 * 0.8, 0.356, 12, False),
                (1.176 * 0.8, 0.350, 12, False))
    assert rivals_rejected(Model(1.177 * 320, 0.348), pan, sizes) is None
    # no other focal length reached (same model, fewer frames, degenerate): nothing decided
    alone = tried((0.8, 0.2, 12, False), (1.3 * 0.8, 0.6, 9, False), (0.2, 0.9, 12, True))
    assert rivals_rejected(Model(320, 0.2), alone, sizes) is None
    assert rivals_rejected(Model(320, 0.2),
                           {**alone, "tried_at_16_deg": tried((1.3 * 0.8, 0.6, 12, False))["tried"]},
                           sizes) is not None
    assert rivals_rejected(Model(320, 0.194), curved, {}) is None  # a camera with a focal prior


def test_long_video_starts_map_every_kth_frame_then_all(forward_walk, walk_without_camera, tmp_path):
    """The cap on the starts' cost, on the walk with the cap at 6 of its 12 frames: every start maps
    frames 0, 2, 4, ... only (a power-of-two stride keeps COLMAP's 1, 2, 4, ... sequential pairs),
    then the winning focal length is mapped once on all 12 frames. It must still find the focal
    length (within 3 %) and every frame (one COLMAP thread, deterministic)."""
    from pipelines.cameras.mapping import mapping_job

    db = tmp_path / "database.db"
    shutil.copy2(walk_without_camera / "sfm" / "database.db", db)
    info = mapping_job(str(db), str(forward_walk / "images"), str(tmp_path / "sparse"), "incremental", False,
                       1, 0, start_images=6)
    starts = info["focal_starts"]
    assert starts["start_images"] == 6 and all(t["registered"] <= 6 for t in starts["tried"]), starts
    assert info["registered"] == 12 and starts["all_images"]["registered"] == 12, info
    rec = pycolmap.Reconstruction(str(tmp_path / "sparse"))
    f_true = read_cam(forward_walk / "cams" / "00000000_cam.txt").K[0, 0]
    assert abs(next(iter(rec.cameras.values())).params[0] / f_true - 1) < 0.03, starts


def test_starts_stride_and_early_stop_rules():
    """strided: None when all fit, else every 2^k-th name; _agree: COLMAP's and the calibrated start
    agree only with every image registered, focal lengths within 1 % and errors within 5 %."""
    from pipelines.cameras.mapping import _agree, strided

    names = [f"{i:05d}.png" for i in range(100)]
    assert strided(names[:40], 40) is None
    assert strided(names[:41], 40) == names[:41:2]
    assert strided(names, 40) == names[::4] and len(names[::4]) == 25
    assert strided(names, 12) == names[::16]

    def t(start, f, err, reg=12):
        return {"start": start, "focal": f, "error": err, "registered": reg}

    assert _agree([t("colmap", 0.967, 0.182), t("calibrated", 0.966, 0.181)], 12)
    assert not _agree([t("colmap", 1.041, 0.614), t("calibrated", 0.807, 0.206)], 12)  # the straight walk
    assert not _agree([t("colmap", 0.967, 0.182), t("calibrated", 0.966, 0.200)], 12)  # errors 10 % apart
    assert not _agree([t("colmap", 0.967, 0.182, 11), t("calibrated", 0.966, 0.181, 11)], 12)
    assert not _agree([t("colmap", 0.967, 0.182)], 12)


def test_forward_paths_move_as_asked():
    """``forward:...`` options: the plain walk is unchanged by them existing, ``turn`` curves the
    walk (an arc, still looking at the scene), ``pan`` turns the gaze by that many degrees,
    ``travel`` sets how far it goes; a bad option is one clear error."""
    from pipelines.errors import GomvsError
    from pipelines.synth.cameras import sample_cameras
    from pipelines.synth.geometry import make_scene

    scene = make_scene("object", 3, False)

    def walk(path):
        cams = sample_cameras(scene, 15, (320, 240), 3, path)
        return np.array([c.center for c in cams]), np.array([c.R[2] for c in cams])

    C0, z0 = walk("forward")
    C, z = walk("forward:turn=0,pan=0")
    assert np.allclose(C, C0, atol=1e-12) and np.allclose(z, z0, atol=1e-12)
    C, z = walk("forward:turn=60")
    steps = np.diff(C, axis=0)
    heading = [np.degrees(np.arctan2(s[1], s[0])) for s in (C[3] - C[0], C[-1] - C[-4])]
    turned = (heading[1] - heading[0] + 180) % 360 - 180
    assert 35 < abs(turned) < 85, turned  # about 60 - 12 deg between the two chords' mid-points, plus jitter
    assert np.degrees(np.arccos(np.clip(z[0] @ z[-1], -1, 1))) < 15  # still facing the scene
    assert len(steps) == 14
    _, z = walk("forward:pan=40")
    assert 33 < np.degrees(np.arccos(np.clip(z[0] @ z[-1], -1, 1))) < 47
    near, _ = walk("forward:travel=0.05")
    far, _ = walk("forward:travel=0.5")
    assert 8 < np.linalg.norm(far[-1] - far[0]) / np.linalg.norm(near[-1] - near[0]) < 12
    with pytest.raises(GomvsError, match="pan=0..60"):
        walk("forward:pan=90")


def _synthetic_model(k1: float, seed: int):
    """pycolmap's synthetic reconstruction (exact observations) with a SIMPLE_RADIAL camera of
    distortion k1, and a copy mapped as if the distortion had been held at zero."""
    pycolmap.set_random_seed(seed)
    o = pycolmap.SyntheticDatasetOptions()
    o.num_rigs, o.num_frames_per_rig, o.num_points3D = 1, 8, 300
    o.camera_params = [1000.0, 512.0, 384.0, k1]
    rec = pycolmap.synthesize_dataset(o)
    held = pycolmap.Reconstruction(rec)
    for cam in held.cameras.values():
        p = np.array(cam.params)
        p[3] = 0.0
        cam.params = p
    ba = pycolmap.BundleAdjustmentOptions()
    ba.refine_extra_params = False
    pycolmap.bundle_adjustment(held, ba)
    return held


def test_distortion_kept_only_when_it_explains_the_images():
    real, _ = decide_distortion(_synthetic_model(-0.08, 1))
    info = decide_distortion(_synthetic_model(-0.08, 1))[1]
    assert info["kept"] and info["error_free"] < 0.2 * info["error_held"]
    assert abs(list(real.cameras.values())[0].params[3] + 0.08) < 0.01  # the lens's k1, recovered
    none, info = decide_distortion(_synthetic_model(0.0, 2))
    assert not info["kept"] and list(none.cameras.values())[0].params[3] == 0.0


HOLO = Path(__file__).resolve().parents[3] / "shared" / "data" / "hololens-office-video"


@pytest.mark.shared
@pytest.mark.slow
def test_hololens_video_depth_scale(tmp_path):
    """The real hand-held video: first SfM made f 33 % too long with k1 = 0.26 and every depth
    0.8x the sensor's; with the distortion held, f +3.7 % at 0.86 px (the model from COLMAP's
    start); with the focal starts f -3.4 % at 0.65 px and the views' depth 0.94-0.98x. Asserted:
    the focal length within 6 %, the median view's depth within 8 %, every view's within 12 %. On one
    COLMAP thread, so the model is the same every run: with two threads a CI run once kept a model
    with 9 frames at 0.58x depth (bench_video runs this video on one thread too)."""
    if not HOLO.is_dir():
        pytest.skip("../shared/data/hololens-office-video absent")
    images = tmp_path / "images"
    shutil.copytree(HOLO / "images", images)
    r = CliRunner().invoke(cli, ["-q", "sfm", str(images), "-w", str(tmp_path / "ws"), "--threads", "1"])
    assert r.exit_code == 0, r.output

    def sensor(stem):
        return cv2.imread(str(HOLO / "gt_depth" / f"{stem}.png"), cv2.IMREAD_UNCHANGED).astype(float) / 1000

    m = depth_scale(tmp_path / "ws", HOLO, sensor)
    ratios = m["views"][np.isfinite(m["views"])]
    assert (len(ratios) >= 10 and abs(np.median(ratios) - 1) < 0.08
            and np.all(np.abs(ratios - 1) < 0.12)), ratios
    assert abs(m["f_ratio"] - 1) < 0.06, m["f_ratio"]


@pytest.mark.shared
@pytest.mark.slow
def test_hololens_video_with_its_recorded_camera(tmp_path):
    """The real video with its recorded K given (`--intrinsics`, one COLMAP thread). Before: mapping
    with it held ended in a wrong structure, 0.92 px, every depth 0.60-1.22x the sensor's. Now the
    free-focal starts find other structures, each re-adjusted with the given K held, and the lowest
    error is kept: 0.69 px, depth 1.01-1.06x (the images fit a 2.7 % shorter focal length than the
    recorded one). Asserted: the given K kept exactly, error under 0.75 px, the median view's depth
    within 4 % and every view's within 8 %."""
    if not HOLO.is_dir():
        pytest.skip("../shared/data/hololens-office-video absent")
    K = read_cam(HOLO / "cams" / "00000000_cam.txt").K
    r = CliRunner().invoke(cli,
                           ["-q", "sfm", str(HOLO / "images"), "-w", str(tmp_path / "ws"), "--threads", "1",
                                 "--intrinsics", f"{K[0, 0]},{K[1, 1]},{K[0, 2]},{K[1, 2]}"])
    assert r.exit_code == 0, r.output

    def sensor(stem):
        return cv2.imread(str(HOLO / "gt_depth" / f"{stem}.png"), cv2.IMREAD_UNCHANGED).astype(float) / 1000

    m = depth_scale(tmp_path / "ws", HOLO, sensor)
    ratios = m["views"][np.isfinite(m["views"])]
    assert len(ratios) == 20 and m["error"] < 0.75, (m["error"], ratios)
    assert abs(np.median(ratios) - 1) < 0.04 and np.all(np.abs(ratios - 1) < 0.08), ratios
    assert abs(m["f_ratio"] - 1) < 1e-6
