"""`gomvs import --refine-poses`: bundle-adjust imported camera poses against the images' own matches.

Why: tracker poses (HoloLens, ARKit, a robot's odometry) are close but not exact, and on a narrow-
baseline video a pose off by a millimetre moves depth by percents. On the HoloLens office video the
images of 11 of the 20 frames disagree with their recorded poses by 3-8 % of depth
(``benchmarks/bench_pose_photo.py``), so the depth stage triangulates through wrong cameras.

The steps (COLMAP via pycolmap, run in a child process by :func:`.colmap_worker.run_isolated`):
1. SIFT features of every view, with its given K (PINHOLE, COLMAP's +0.5 pixel-centre convention);
2. matches between the views, exhaustive up to ``EXHAUSTIVE_MAX`` views, else each view with the
   views the given cameras say overlap it (the import's own pair score), geometrically verified;
3. points triangulated through the current cameras (COLMAP's point triangulator), then a bundle
   adjustment of the poses and points, intrinsics held unless asked, observations over 4 px / under
   1.5 deg dropped (the mapper's filter); this triangulate-adjust round repeats until it converges
   (at most 10 rounds);
4. the gauge: a similarity onto the given cameras' orientations and centres, so the scene stays in
   the given units and frame (centres alone turned every HoloLens camera by 2.4 deg); views with too
   few observations keep their given pose (held constant in the adjustment);
5. the refined poses are kept only when they lower the reprojection error of the same tracks by
   20 %; otherwise the given cameras stay as they are, byte for byte.
The returned record holds each view's move (centre in scene units, rotation in degrees) and error.
The result does not depend on ``--threads`` (as `gomvs sfm`'s, :mod:`.repeatable`): image ids in name
order after extraction, each pair's RANSAC seeded, triangulation and adjustment on one thread up to
:data:`.repeatable.SINGLE_THREAD_IMAGES` views.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import GomvsError
from .repeatable import ids_in_name_order, mapping_threads, seeded_verification

EXHAUSTIVE_MAX = 40
"""Up to this many views every pair is matched; above, each view with its ``PAIRS_PER_VIEW`` best."""
PAIRS_PER_VIEW = 12
MIN_OBSERVATIONS = 40
"""A view needs this many triangulated observations to have its pose refined; fewer keeps it as given."""
MIN_VIEWS = 3
"""Fewer views with enough observations than this is an error: nothing to refine against."""
MAX_ROUNDS = 10
"""Triangulate-then-adjust rounds, until a round adds under 1 % more points and changes the mean
error by under 1 %. On perturbed synthetic scenes (0.5 deg, 1 % of the distance) the cams' error
relative to each other fell 0.53 -> 0.13 px (object) and 1.10 -> 0.37 px (room) from 1 to 3 rounds;
on DTU with its cams perturbed by 0.3 deg (7.6 px) 5.4 px after 3 rounds, 1.1 px after 6."""
MIN_GAIN = 0.2
"""The refined poses are kept only when they lower the mean reprojection error of the same tracks
by this share (as the given poses explain them, points re-fitted): poses that were right already
(DTU's calibrated cams: 0.456 -> 0.429 px, 6 %) then stay exactly as given, instead of taking the
adjustment's noise (0.03-0.19 deg on DTU, over 1 px at 800x600); perturbed synthetic cams gain
85 %, the HoloLens video's tracker poses 35 %."""


def _colmap_pinhole(K: np.ndarray) -> list[float]:
    """Workspace K (pixel centres at integers) -> COLMAP PINHOLE params (centres at +0.5)."""
    return [float(K[0, 0]), float(K[1, 1]), float(K[0, 2]) + 0.5, float(K[1, 2]) + 0.5]


def _rotation_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    c = (np.trace(Ra @ Rb.T) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def gauge(R_new: np.ndarray, c_new: np.ndarray, R_given: np.ndarray, c_given: np.ndarray
          ) -> tuple[float, np.ndarray, np.ndarray]:
    """The similarity world_given = s R world_new + t that puts refined cameras back in the given frame.

    R_new, R_given [N, 3, 3] world->camera rotations; c_new, c_given [N, 3] centres. The rotation is
    the chordal mean of the per-view R_given^T R_new (the camera orientations fix it on any path,
    where centres alone leave the rotation about a straight path free: a straight video walk turned
    every camera by 2.4 deg that way); then scale and translation are the least-squares fit of the
    centres (Umeyama's, with the rotation fixed)."""
    M = np.einsum("nji,njk->ik", R_given, R_new)  # sum of R_given^T R_new
    U, _, Vt = np.linalg.svd(M)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    a, b = c_new - c_new.mean(0), c_given - c_given.mean(0)
    ra = a @ R.T
    s = float((ra * b).sum() / (a * a).sum()) if (a * a).sum() > 0 else 1.0
    return s, R, c_given.mean(0) - s * R @ c_new.mean(0)


def moved_pose(E: np.ndarray, s: float, R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R_c', t_c') of the world->camera pose E [4,4] after world' = s R world + t: a camera
    x = R_c world + t_c becomes x' = s R_c world + s t_c, i.e. R_c' = R_c R^T and t_c' = s t_c - R_c' t
    (depth scales by s)."""
    Rc = E[:3, :3] @ R.T
    return Rc, s * E[:3, 3] - Rc @ t


def view_errors(rec, ids: list[int]) -> np.ndarray:
    """Mean reprojection error (px) of each image's observations in ``rec`` (PINHOLE cameras)."""
    out = []
    for i in ids:
        im = rec.image(i)
        fx, fy, cx, cy = list(rec.cameras[im.camera_id].params)[:4]
        obs = [(p.xy, rec.points3D[p.point3D_id].xyz) for p in im.points2D if p.has_point3D()]
        if not obs:
            out.append(np.nan)
            continue
        xy = np.array([o[0] for o in obs])
        X = np.array([o[1] for o in obs])
        E = im.cam_from_world().matrix()
        c = X @ E[:, :3].T + E[:, 3]
        uv = np.stack([fx * c[:, 0] / c[:, 2] + cx, fy * c[:, 1] / c[:, 2] + cy], 1)
        out.append(float(np.linalg.norm(uv - xy, axis=1).mean()))
    return np.array(out)


def _given_error(rec, ids: list[int], Es: list[np.ndarray], params: dict) -> tuple[float, np.ndarray]:
    """Mean reprojection error of ``rec``'s tracks through the given poses and intrinsics, with only
    the points adjusted: what the refined poses are compared against; and per view."""
    import pycolmap

    g = pycolmap.Reconstruction(rec)
    for k, i in enumerate(ids):
        g.frame(g.image(i).frame_id).rig_from_world = pycolmap.Rigid3d(Es[k][:3, :4])
    for cid, c in g.cameras.items():
        c.params = params[cid]
    config = pycolmap.BundleAdjustmentConfig()
    for i in ids:
        config.add_image(i)
        config.set_constant_rig_from_world_pose(g.image(i).frame_id)
    for cid in g.cameras:
        config.set_constant_cam_intrinsics(cid)
    ba = pycolmap.BundleAdjustmentOptions()
    ba.refine_focal_length = ba.refine_principal_point = ba.refine_extra_params = False
    pycolmap.create_default_bundle_adjuster(ba, config, g).solve()
    return _mean_error(g), view_errors(g, ids)


def _mean_error(rec) -> float:
    """Mean reprojection error (px) of the current poses and points (the stored per-point errors are
    only brought up to date on request)."""
    rec.update_point_3d_errors()
    return float(rec.compute_mean_reprojection_error())


def match_pairs(pairs: dict[int, list[int]] | None, names: list[str]) -> list[tuple[str, str]] | None:
    """Image-name pairs to match: None (every pair) for small sets, else each view and its overlap list."""
    if len(names) <= EXHAUSTIVE_MAX or pairs is None:
        return None
    out = set()
    for v, srcs in pairs.items():
        for s in srcs[:PAIRS_PER_VIEW]:
            out.add(tuple(sorted((names[v], names[s]))))
    return sorted(out)


def refine_job(database: str, image_dir: str, names: list[str], Ks: list, extrinsics: list,
               pairs: list | None, pairs_path: str, refine_intrinsics: bool, max_features: int,
               num_threads: int, seed: int) -> dict:
    """The whole refinement in the COLMAP child (see the module doc). ``names[i]`` is view i's image
    in ``image_dir``, ``Ks[i]`` its 3x3 K (workspace convention), ``extrinsics[i]`` its 4x4
    world->camera. Returns {"extrinsics", "Ks", "views": per-view record, ...} (plain lists)."""
    import pycolmap

    pycolmap.set_random_seed(seed)
    Ks = [np.asarray(k, dtype=np.float64) for k in Ks]
    Es = [np.asarray(e, dtype=np.float64) for e in extrinsics]
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "PINHOLE"
    ext = pycolmap.FeatureExtractionOptions()
    ext.num_threads = num_threads
    ext.max_image_size = -1
    ext.sift.max_num_features = max_features
    # One camera when every view has the same K (a video): refining intrinsics then frees one K.
    shared = all(np.allclose(k, Ks[0], rtol=1e-9, atol=1e-9) for k in Ks)
    mode = pycolmap.CameraMode.SINGLE if shared else pycolmap.CameraMode.PER_IMAGE
    pycolmap.extract_features(database, image_dir, image_names=names, camera_mode=mode,
                              reader_options=reader, extraction_options=ext, device=pycolmap.Device.cpu)
    ids_in_name_order(database)  # not in the order the extraction threads finished
    m = pycolmap.FeatureMatchingOptions()
    m.num_threads = num_threads
    v = seeded_verification(seed)  # RANSAC per pair, not per thread
    if pairs is None:
        pycolmap.match_exhaustive(database, matching_options=m, verification_options=v,
                                  device=pycolmap.Device.cpu)
    else:
        Path(pairs_path).write_text("".join(f"{a} {b}\n" for a, b in pairs))
        p = pycolmap.ImportedPairingOptions()
        p.match_list_path = pairs_path
        pycolmap.match_image_pairs(database, matching_options=m, pairing_options=p, verification_options=v,
                                   device=pycolmap.Device.cpu)
    num_threads = mapping_threads(num_threads, len(names), True)  # triangulation and adjustment

    # The given cameras, under the database's own camera and image ids (the triangulator reads its
    # matches by image id).
    db = pycolmap.Database.open(database)
    try:
        by_name = {im.name: im for im in db.read_all_images()}
        for i, n in enumerate(names):
            cam = db.read_camera(by_name[n].camera_id)
            cam.params = _colmap_pinhole(Ks[i])
            db.update_camera(cam)
        cams = {c.camera_id: c for c in db.read_all_cameras()}
        keypoints = {n: np.asarray(db.read_keypoints(by_name[n].image_id))[:, :2] for n in names}
    finally:
        db.close()
    rec = pycolmap.Reconstruction()
    ids = []
    for i, n in enumerate(names):
        im = by_name[n]
        if not rec.exists_camera(im.camera_id):
            rec.add_camera_with_trivial_rig(cams[im.camera_id])
        img = pycolmap.Image(name=n, keypoints=keypoints[n].astype(np.float64), camera_id=im.camera_id,
                             image_id=im.image_id)
        rec.add_image_with_trivial_frame(img, pycolmap.Rigid3d(Es[i][:3, :4]))
        ids.append(im.image_id)
    opts = pycolmap.IncrementalPipelineOptions()
    opts.num_threads = num_threads
    ba = pycolmap.BundleAdjustmentOptions()
    ba.refine_focal_length = ba.refine_principal_point = bool(refine_intrinsics)
    ba.refine_extra_params = False
    ba.ceres.solver_options.num_threads = num_threads
    mapper = opts.mapper
    # Rounds of triangulate -> adjust: matches that the given poses put over the triangulator's
    # 4 px are found again through the adjusted poses (a 0.5 deg error is ~3 px at 256x192: the
    # first round keeps about a third of the points a true pose gives).
    last = None
    for round_ in range(MAX_ROUNDS):
        rec = pycolmap.triangulate_points(rec, database, image_dir, str(Path(database).parent / "tri"),
                                          options=opts, refine_intrinsics=False)
        obs = [sum(p.has_point3D() for p in rec.image(i).points2D) for i in ids]
        free = [k for k, o in enumerate(obs) if o >= MIN_OBSERVATIONS]
        if len(free) < MIN_VIEWS:
            raise GomvsError(f"--refine-poses: only {len(free)} of {len(names)} views match the others "
                             f"well enough (>= {MIN_OBSERVATIONS} triangulated points each, need {MIN_VIEWS} "
                             "views); the images share too little texture for refinement: import without "
                             "--refine-poses")
        if round_ == 0:
            points_before = rec.num_points3D()
            err_before = _mean_error(rec)
        config = pycolmap.BundleAdjustmentConfig()
        for k, i in enumerate(ids):
            config.add_image(i)
            if k not in free:
                config.set_constant_rig_from_world_pose(rec.image(i).frame_id)
        if len(free) == len(ids):  # else the held views fix it; the similarity below fixes it for good
            config.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
        for _ in range(2):
            pycolmap.create_default_bundle_adjuster(ba, config, rec).solve()
            om = pycolmap.ObservationManager(rec)
            om.filter_observations_with_negative_depth()
            om.filter_all_points3D(mapper.filter_max_reproj_error, mapper.filter_min_tri_angle)
        now = (rec.num_points3D(), _mean_error(rec))
        if last is not None and now[0] < 1.01 * last[0] and abs(now[1] - last[1]) < 0.01 * last[1]:
            break
        last = now
    rounds = round_ + 1
    err_after = _mean_error(rec)
    err_given, view_given = _given_error(rec, ids, Es, {by_name[n].camera_id: _colmap_pinhole(Ks[i])
                                                         for i, n in enumerate(names)})
    view_after = view_errors(rec, ids)
    kept = err_after < (1 - MIN_GAIN) * err_given

    # Gauge: the refined centres onto the given ones (the adjusted views only: held views are given).
    given_c = np.array([-Es[k][:3, :3].T @ Es[k][:3, 3] for k in range(len(names))])
    new_E = [np.vstack([rec.image(i).cam_from_world().matrix(), [0, 0, 0, 1]]) for i in ids]
    new_c = np.array([-E[:3, :3].T @ E[:3, 3] for E in new_E])
    s, R, t = gauge(np.array([new_E[k][:3, :3] for k in free]), new_c[free],
                    np.array([Es[k][:3, :3] for k in free]), given_c[free])
    out_E, out_K, views = [], [], []
    for k, (i, E) in enumerate(zip(ids, new_E)):
        Rc, tc = moved_pose(E, s, R, t)
        if k not in free:
            Rc, tc = Es[k][:3, :3], Es[k][:3, 3]
        # the move the refinement makes (recorded also when it is not kept)
        views.append({"observations": int(obs[k]), "refined": k in free,
                      "error_given_px": round(float(view_given[k]), 4),
                      "error_after_px": round(float(view_after[k]), 4),
                      "centre_move": float(np.linalg.norm(-Rc.T @ tc - given_c[k])),
                      "rotation_move_deg": _rotation_deg(Rc, Es[k][:3, :3])})
        if not kept:
            Rc, tc = Es[k][:3, :3], Es[k][:3, 3]
        F = np.eye(4)
        F[:3, :3], F[:3, 3] = Rc, tc
        out_E.append(F)
        c = rec.cameras[rec.image(i).camera_id]
        K = Ks[k].copy()
        if refine_intrinsics and kept:
            fx, fy, cx, cy = list(c.params)
            K[0, 0], K[1, 1], K[0, 2], K[1, 2] = fx, fy, cx - 0.5, cy - 0.5
        out_K.append(K)
    spread = float(np.linalg.norm(given_c - given_c.mean(0), axis=1).mean())
    return {"extrinsics": [e.tolist() for e in out_E], "Ks": [k.tolist() for k in out_K], "views": views,
            "points": int(rec.num_points3D()), "points_triangulated": int(points_before),
            "error_before_px": round(err_before, 4), "error_after_px": round(err_after, 4),
            "error_given_px": round(err_given, 4), "kept": bool(kept), "rounds": rounds,
            "gauge_scale": float(s), "centre_spread": spread,
            "held_views": [k for k in range(len(names)) if k not in free]}


def refine_cams(run, ids: list[int], cams: dict, image_dir: Path, pairs: dict | None, refine_intrinsics: bool,
                num_threads: int, max_features: int = 8192, seed: int = 0) -> tuple[dict, dict]:
    """Refine the imported ``cams`` (view id -> Camera, K at its image's resolution) against the images
    ``image_dir/<view name>.*`` in a COLMAP child; ``pairs`` (view id -> overlapping view ids, best
    first) picks the pairs to match on large sets. The given cams are kept in sfm/given_cams/.
    Returns (refined cams, manifest record); the cams are the given ones when the refinement gains
    under MIN_GAIN (the record then says ``applied: false`` and the moves it would have made)."""
    from .. import log
    from ..io import Camera, view_name, write_cam
    from .colmap_worker import run_isolated

    names = {i: next(p.name for p in sorted(image_dir.glob(f"{view_name(i)}.*"))) for i in ids}
    index = {v: k for k, v in enumerate(ids)}
    listed = None if pairs is None else {index[v]: [index[s] for s in ss if s in index] for v,
                                         ss in pairs.items()}
    work = run.out("sfm", "refine_poses", "x").parent
    with log.status(f"refining {len(ids)} imported poses (features, matches, bundle adjustment)"):
        r = run_isolated("refine_job", run.out("sfm", "refine_poses.log"), log.verbose(),
                         database=str(work / "database.db"), image_dir=str(image_dir),
                         names=[names[i] for i in ids], Ks=[cams[i].K.tolist() for i in ids],
                         extrinsics=[cams[i].extrinsic.tolist() for i in ids],
                         pairs=match_pairs(listed, [names[i] for i in ids]),
                         pairs_path=str(work / "pairs.txt"), refine_intrinsics=refine_intrinsics,
                         max_features=max_features, num_threads=num_threads, seed=seed)
    out = {}
    for k, i in enumerate(ids):
        c = cams[i]
        write_cam(run.out("sfm", "given_cams", f"{view_name(i)}_cam.txt"), c)
        out[i] = Camera(np.asarray(r["extrinsics"][k]), np.asarray(r["Ks"][k]), c.depth_min, c.depth_interval,
                        c.depth_num, c.depth_max)
    import shutil

    shutil.rmtree(work, ignore_errors=True)  # the database: large, and remade by any rerun
    moves = np.array([v["centre_move"] for v in r["views"]])
    turns = np.array([v["rotation_move_deg"] for v in r["views"]])
    record = {"applied": r["kept"], "refined_views": (len(ids) - len(r["held_views"])) if r["kept"] else 0,
              "held_views": [ids[k] for k in r["held_views"]], "points": r["points"],
              "error_given_px": r["error_given_px"], "error_after_px": r["error_after_px"],
              "min_gain": MIN_GAIN, "rounds": r["rounds"],
              "gauge_scale": r["gauge_scale"], "centre_move_median": float(np.median(moves)),
              "centre_move_max": float(moves.max()),
              "centre_move_over_spread": float(np.median(moves) / r["centre_spread"])
              if r["centre_spread"] > 0 else 0.0, "rotation_move_median_deg": float(np.median(turns)),
              "rotation_move_max_deg": float(turns.max()), "given_cams": "sfm/given_cams",
              "views": {view_name(i): r["views"][k] for k, i in enumerate(ids)}}
    if not r["kept"]:
        log.warn(f"--refine-poses: the given poses already explain the matches (reprojection error "
                 f"{r['error_given_px']:.3f} px, refined {r['error_after_px']:.3f} px: under {MIN_GAIN:.0%} "
                 "lower); kept as given")
        return dict(cams), record
    log.logger.info(f"--refine-poses: {record['refined_views']} of {len(ids)} poses refined, "
                    f"reprojection error {r['error_given_px']:.2f} -> {r['error_after_px']:.2f} px, camera "
                    f"centres moved by {record['centre_move_median']:.3g} (median, scene units), "
                    f"{record['rotation_move_median_deg']:.2f} deg")
    if r["held_views"]:
        log.warn(f"--refine-poses: {len(r['held_views'])} view(s) matched too few points and keep their "
                 f"given pose (e.g. view {ids[r['held_views'][0]]})")
    return out, record
