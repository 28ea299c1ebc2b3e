"""COLMAP mapping (run in the child process of :mod:`pipelines.cameras.colmap_worker`).

Incremental mapping is a local search: the model it reaches depends on the first image pair and
on the focal length it starts from. With wide baselines every start ends in the same model; on a
forward-moving video it does not. Measured on a synthetic straight walk (12 frames, object 6 m
away, true f 323 px, COLMAP's start 1.2 x 400 = 480 px): starts at 320, 400 and 480 px all
reached f = 416 px (1.29x) at 0.615 px mean reprojection error, with every depth 0.68-0.81x the
truth after aligning the camera centres; starts at 240 and 600 px reached f = 322 px at 0.208 px
and the true depth (the known camera gives 0.212 px). The error surface around the wrong model is
flat (f held at 1.0-1.4x and re-adjusted: 0.613-0.623 px), so refining, or a focal-length
covariance taken there, cannot tell; only another start does. Hence :func:`focal_starts`: when
the model has little parallax (a video-like sequence), map again from the focal length the image
pairs' fundamental matrices give (:func:`self_calibrated`, held while mapping) and from a spread
of focal lengths, and keep the model that explains the images best. The spread alone was not
enough: on one COLMAP thread (deterministic) every start of it ended in the wrong model.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np

from ..errors import GomvsError
from .given_camera import camera_record, given_camera_model
from .refine import (
    BA_THREADS,
    UNRELIABLE_EPIPOLAR,
    decide_distortion,
    escape_via_principal_point,
    free_sizes,
    implausible,
    never_degenerate,
    parallax,
    refined,
    rivals_rejected,
    set_focal,
    unreliable_focal,
)
from .repeatable import mapping_threads

FOCAL_STARTS = (0.6, 0.87, 1.7)
"""Focal lengths (x the longest image side) mapping also starts from on a weak-parallax sequence,
beside COLMAP's 1.2: horizontal fields of view of about 80, 60 and 33 degrees on a landscape frame."""

LOW_INIT_ANGLE = 2.0
"""First-pair triangulation angle (deg) mapping falls back to when no start found a first pair at
COLMAP's 16 (which it halves a few times itself): a slow walk (travel 8 % of the distance) whose
pairs all failed there mapped at 2 (f 1.008x, 0.16 px). Above the 1.5 deg below which the mapper
drops points."""

FIRST_ANGLE_ENV = "GOMVS_TEST_FIRST_ANGLE"
"""Test hook, not an option: this environment variable (degrees) replaces COLMAP's 16 deg as the first
round's first-pair angle (the 2-deg round and the weak-parallax threshold keep theirs). Whether the
first round finds a pair on a slow walk depends on the CPU's last bits (sf15, session 9), so a test
sets it out of reach (COLMAP halves it twice) to make the 2-deg round run on every machine. Read in
the mapping child, which inherits the parent's environment; the record then holds
``first_angle_hook``."""

START_IMAGES = 40
"""Most images a focal start maps; a longer video's starts map every k-th frame (:func:`strided`)."""


def mapping_job(database: str, image_dir: str, output: str, mapper: str, fixed_intrinsics: bool,
                num_threads: int, seed: int, start_images: int = START_IMAGES, refine: str = "none",
                repeatable: bool = False) -> dict:
    """Map, keep the model with the most registered images, write it to ``output`` (binary).

    If incremental mapping leaves images out, it is retried once with relaxed registration
    thresholds (weakly linked views, e.g. a sparse ring) and the better model is kept. A model
    with little parallax is mapped again from other focal lengths (:func:`focal_starts`); with the
    camera given, from other focal lengths only to find other structures for it, where the given
    camera is then held or, with ``refine`` ("focal", "focal+principal-point"), refined from
    (:func:`.given_camera.given_camera_model`). A degenerate model (:func:`.refine.implausible`) is never
    kept: one error line instead.

    Lens distortion is decided after mapping, not during it (:func:`decide_distortion`): with the
    distortion held at zero the mapper refines the focal length only; a final bundle adjustment
    then frees the distortion and keeps it only if it explains the observations clearly better.
    Refining both from the start lets a forward-moving video trade focal length against radial
    distortion (both only scale the radial image flow): a hand-held HoloLens video came out with
    k1 = 0.26 and f 33 % too long, and every undistorted depth map 0.8x the true depth.

    ``repeatable``: mapping and its adjustments on one thread up to
    :data:`.repeatable.SINGLE_THREAD_IMAGES` images, and a long video's focal starts (on every k-th
    frame) too, so the model does not depend on thread timing (:mod:`.repeatable`).
    """
    import pycolmap

    def options(relaxed: bool, hold_distortion: bool = True, hold_focal: bool = False,
                low_angle: bool = False, free_focal: bool = False, names: list[str] | None = None):
        o = pycolmap.IncrementalPipelineOptions()
        o.num_threads = 1 if repeatable and names is not None else num_threads
        o.random_seed = seed
        if (fixed_intrinsics and not free_focal) or hold_focal:
            o.ba_refine_focal_length = o.ba_refine_principal_point = o.ba_refine_extra_params = False
        elif hold_distortion:
            o.ba_refine_extra_params = False
        if relaxed:
            o.mapper.abs_pose_min_num_inliers = 15
            o.mapper.abs_pose_min_inlier_ratio = 0.1
        if low_angle:
            o.mapper.init_min_tri_angle = LOW_INIT_ANGLE
        return o

    def incremental(relaxed: bool, hold_distortion: bool = True, db: str = database, hold_focal: bool = False,
                    names: list[str] | None = None, low_angle: bool = False, free_focal: bool = False):
        pycolmap.set_random_seed(seed)
        o = options(relaxed, hold_distortion, hold_focal, low_angle, free_focal, names)
        if names is not None:  # a focal start on every k-th frame of a long video
            o.image_names = names
        if hook is not None and not low_angle:  # here, not in options(): its angle is also the threshold
            o.mapper.init_min_tri_angle = hook
        recs = pycolmap.incremental_mapping(db, image_dir, str(out_try), options=o)
        return max(recs.values(), key=lambda r: r.num_reg_images(), default=None), len(recs)

    def global_():
        pycolmap.set_random_seed(seed)
        o = pycolmap.GlobalPipelineOptions()
        o.num_threads = num_threads
        o.random_seed = seed
        if fixed_intrinsics:
            ba = o.mapper.bundle_adjustment
            ba.refine_focal_length = ba.refine_principal_point = ba.refine_extra_params = False
        recs = pycolmap.global_mapping(database, image_dir, str(out_try), options=o)
        return max(recs.values(), key=lambda r: r.num_reg_images(), default=None), len(recs)

    hook = float(os.environ[FIRST_ANGLE_ENV]) if os.environ.get(FIRST_ANGLE_ENV) else None
    db = pycolmap.Database.open(database)
    n_images = db.num_images()
    _, geoms = db.read_two_view_geometries()
    verified = sum(len(g.inlier_matches) >= 15 for g in geoms)
    kinds = pycolmap.TwoViewGeometryConfiguration
    epipolar = sum(len(g.inlier_matches) >= 15 and g.config in (kinds.CALIBRATED, kinds.UNCALIBRATED,
                                                                 kinds.CALIBRATED_RIG) for g in geoms)
    db.close()
    num_threads = mapping_threads(num_threads, n_images, repeatable)  # the closures above read it
    BA_THREADS[0] = num_threads
    out = Path(output)
    out_try = out.parent / (out.name + ".try")
    out_try.mkdir(parents=True, exist_ok=True)
    best, models = global_() if mapper == "global" else incremental(False)
    relaxed = False
    if mapper == "incremental" and (best is None or best.num_reg_images() < n_images):
        retry, _ = incremental(True)
        if retry is not None and (best is None or retry.num_reg_images() > best.num_reg_images()):
            best, relaxed = retry, True
    low = False
    if mapper == "incremental" and fixed_intrinsics and best is None and verified:
        best, relaxed, low = incremental(True, low_angle=True)[0], True, True
    distortion = starts = camera = None
    if fixed_intrinsics:
        db = pycolmap.Database.open(database)
        given = {c.camera_id: np.array(c.params) for c in db.read_all_cameras()}
        db.close()
    if fixed_intrinsics and best is not None and (mapper == "incremental" or refine != "none"):
        # GLOMAP's model gets no other structures, only the refinement asked for
        starts_from = FOCAL_STARTS if mapper == "incremental" else ()
        best, starts = given_camera_model(best, database, out_try, options(relaxed).mapper.init_min_tri_angle,
                                          lambda copy, rel=relaxed, low=low: incremental(
                                              rel, db=copy, low_angle=low, free_focal=True)[0], starts_from,
                                          refine)
        never_degenerate(best, starts, free_sizes(database) if refine != "none" else {},
                         advice="hold the given camera (drop --refine-intrinsics)" if refine != "none" else
                         "check the given camera, or use frames taken further apart")
        if refine != "none" and best is not None and starts is not None and "parallax_deg" in starts:
            starts["unreliable"] = unreliable_focal(starts["parallax_deg"], epipolar, verified)
    if fixed_intrinsics:
        camera = camera_record(given, best, refine)
    if mapper == "incremental" and not fixed_intrinsics:
        if best is not None and best.num_reg_images() < n_images:  # held distortion may stop a distorted lens
            free, _ = incremental(relaxed, hold_distortion=False)
            if free is not None and free.num_reg_images() > best.num_reg_images():
                best = free
        # also when no model came out: the initial-pair search depends on the focal length it assumes
        first_round = kept = None
        for low in (False, True):
            found, starts = focal_starts(best, database, out_try, options(relaxed).mapper.init_min_tri_angle,
                                         lambda copy, hold=False, names=None, low=low, rel=relaxed:
                                             incremental(rel, db=copy, hold_focal=hold, names=names,
                                                         low_angle=low)[0],
                                         seed, start_images, epipolar >= UNRELIABLE_EPIPOLAR * verified)
            if kept is not None and (found is None or kept[0].num_reg_images() >= found.num_reg_images()):
                found = kept[0]  # the first round's (16 deg) model registered as many or more: it wins a tie
                if starts is not None:
                    starts["chosen"] = f"{kept[1]} at 16 deg"
            if (found is not None and 2 * found.num_reg_images() > n_images) or not verified or low:
                break
            if found is not None and starts is None:  # wide parallax, plausible: the first pair's angle is
                break  # not what left photos out (unrelated or unmatched ones); a second mapping cannot help
            # no start found a first pair, only degenerate models (:func:`implausible`), or none that
            # registers half the frames: again, with every first pair's angle allowed down to 2 deg
            first_round = None if starts is None else starts["tried"]
            kept = None if found is None else (found, None if starts is None else starts["chosen"])
            best, relaxed = incremental(True, low_angle=True)[0], True
        best = found
        if starts is not None and first_round is not None:
            starts["tried_at_16_deg"] = first_round
        if best is not None and starts is not None:  # weak parallax: the mapper may sit in a wrong structure
            best, starts["principal_point_escape"] = escape_via_principal_point(best)
            # before the distortion step: the starts' errors, which it compares, are with distortion held
            starts["focal_decided"] = rivals_rejected(best, starts, free_sizes(database))
            starts["unreliable"] = None if starts["focal_decided"] else unreliable_focal(
                starts["parallax_deg"], epipolar, verified)
        if best is not None:
            best, distortion = decide_distortion(best)
        never_degenerate(best, starts, free_sizes(database))
    if best is None or best.num_reg_images() < 2:
        got = 0 if best is None else best.num_reg_images()
        if verified:  # the photos do overlap: the geometry, not the content, is the problem
            raise GomvsError(f"SfM registered {got} of {n_images} images although {verified} image "
                             "pair(s) match: COLMAP found no pair of photos with enough baseline to start "
                             "from (viewpoints too close together, or too few photos); add photos taken from "
                             "further apart")
        raise GomvsError(f"SfM registered {got} of {n_images} images: no image pair shares enough features "
                         "(different scenes, no overlap or no texture); take overlapping photos of one scene")
    out.mkdir(parents=True, exist_ok=True)
    best.write(str(out))
    shutil.rmtree(out_try, ignore_errors=True)
    return {"registered": best.num_reg_images(), "images": n_images, "points": best.num_points3D(),
            "reprojection_error": float(best.compute_mean_reprojection_error()), "relaxed_retry": relaxed,
            "models": models, "distortion": distortion, "focal_starts": starts, "low_first_angle": low,
            "camera": camera, "threads": num_threads, **({} if hook is None else {"first_angle_hook": hook})}


def focal_starts(rec, database: str, folder: Path, min_angle: float, remap, seed: int = 0,
                 max_images: int = START_IMAGES, epipolar: bool = True):
    """Map a weak-parallax model again from a self-calibrated focal length and from each one in
    FOCAL_STARTS, and keep the best: most registered images, then the lowest mean reprojection
    error (a wrong model left 3x the error of the right one in every case measured; the error
    of the same model varies by < 2 %).

    Weak parallax = the model's median widest ray angle (:func:`parallax`) below ``min_angle``,
    COLMAP's own minimum for the first image pair (16 deg): a video or a short, forward baseline;
    no model at all counts as weak. Only cameras without a focal-length prior (EXIF) are started
    elsewhere. ``remap(db, hold, names)`` maps from a copy of the database, with the focal length
    held if ``hold``, on the images ``names`` only if given.

    Cost (up to 5 mappings): the free starts are skipped when COLMAP's model and the calibrated one
    agree (:func:`_agree`), two different kinds of start reaching one model. Above ``max_images``
    images the starts map every k-th image only (:func:`strided`) and the winning focal length is
    then mapped once on all of them (held, then refined), so a long video pays about two full
    mappings, not five. Where ``epipolar`` (enough pairs with a fundamental matrix: not
    :func:`unreliable_focal`), a model whose focal length is over CALIBRATION_SPAN times from the
    self-calibrated one is degenerate too (recorded, never chosen). Returns (model, record of the
    starts or None when not tried)."""
    import pycolmap

    angle = 0.0 if rec is None else parallax(rec)
    sizes = free_sizes(database)
    db = pycolmap.Database.open(database)
    try:
        names = sorted(im.name for im in db.read_all_images())
    finally:
        db.close()
    if not sizes or (angle >= min_angle and implausible(rec, sizes) is None):
        return rec, None
    subset = strided(names, max_images)

    def summary(r, start):
        f = [float(c.params[c.focal_length_idxs()[0]]) / sizes.get(i, max(c.width, c.height))
             for i, c in r.cameras.items()]
        return {"start": start, "focal": round(float(np.median(f)), 4), "registered": r.num_reg_images(),
                "error": round(float(r.compute_mean_reprojection_error()), 4)}

    tried, best, best_try = [], None, None

    calibrated, _, reference = self_calibrated(database, folder, sizes,
                                               lambda copy, hold: remap(copy, hold, subset), seed)

    def consider(r, start):
        nonlocal best, best_try
        if r is None:
            return
        tried.append(summary(r, start))
        why = implausible(r, sizes) or (disagrees(r, reference) if epipolar else None)
        if why is not None:  # recorded, never chosen
            tried[-1]["implausible"] = why
        elif best_try is None or ((tried[-1]["registered"], -tried[-1]["error"])
                                > (best_try["registered"], -best_try["error"])):
            best, best_try = r, tried[-1]

    consider(rec if subset is None else remap(database, False, subset), "colmap")
    consider(calibrated, "calibrated")
    stopped = _agree(tried, len(subset or names))
    for start in () if stopped else FOCAL_STARTS:
        copy = folder / f"focal-{start}.db"
        shutil.copy2(database, copy)
        set_focal(str(copy), {i: start * side for i, side in sizes.items()})
        r = remap(str(copy), False, subset)
        copy.unlink(missing_ok=True)
        consider(r, start)
    record = {"parallax_deg": round(angle, 2), "chosen": None if best_try is None else best_try["start"],
              "tried": tried, "stopped_early": stopped, "start_images": len(subset or names)}
    if subset is not None:  # the starts saw every k-th image: map all of them from the winner's focal length
        won, won_try = best, best_try
        wrong = rec is None or implausible(rec, sizes) or (disagrees(rec, reference) if epipolar else None)
        best, record["chosen"] = (None, None) if wrong else (rec, "colmap")
        if won_try is not None and won_try["start"] != "colmap":
            focal = {i: float(c.params[c.focal_length_idxs()[0]]) for i, c in won.cameras.items()}
            full = _map_held(database, folder, focal, lambda copy: remap(copy, True, None), "winner")
            if full is not None:
                record["all_images"] = summary(full, won_try["start"])
                ours = (record["all_images"]["registered"], -record["all_images"]["error"])
                why = implausible(full, sizes) or (disagrees(full, reference) if epipolar else None)
                if why is not None:
                    record["all_images"]["implausible"] = why
                elif best is None or ours > (best.num_reg_images(),
                                             -float(best.compute_mean_reprojection_error())):
                    best, record["chosen"] = full, won_try["start"]
    return best, record


def self_calibrated(database: str, folder: Path, sizes: dict, remap, seed: int):
    """A model mapped with the focal length held where the fundamental matrices of the image pairs
    put it (COLMAP's view-graph calibration, the self-calibration GLOMAP runs before global
    mapping), then refined in one bundle adjustment. Holding it matters: on the straight walk
    (true f 323 px) mapping with f held at 0.7-1.0x the truth ended in the right model every time
    and at >= 1.1x in the wrong one; with f free, starts at 1.0x and 1.5x both ended in the wrong one
    (1.29x) and 1.2x in the right one (`--threads 1`). The refinement afterwards finds the truth:
    the calibration's 0.985x became 1.000x. ``remap(db, hold)``. Returns (model or None, "calibrated",
    the calibrated focal lengths: camera id -> px, or None)."""
    import pycolmap

    copy = folder / "calibrated.db"
    shutil.copy2(database, copy)
    try:
        o = pycolmap.ViewGraphCalibrationOptions()
        o.random_seed = seed
        before = _focals(str(copy))
        # false, or focal lengths unchanged: no pair had a fundamental matrix to calibrate from (on a
        # very short walk every pair is explained by a homography)
        if not pycolmap.calibrate_view_graph(str(copy), o) or _focals(str(copy)) == before:
            return None, "calibrated", None
        reference = _focals(str(copy))
        r = remap(str(copy), True)  # this copy: calibration may also have re-weighed its pairs
    finally:
        copy.unlink(missing_ok=True)
    return refined(r), "calibrated", reference


CALIBRATION_SPAN = 2.0
"""Most factor a free model's focal length may lie from the self-calibrated one (the image pairs'
fundamental matrices) where enough pairs have one. Measured (`--threads 1` unless said): the right
model against the calibration: straight walk 1.000x vs 0.985x, curved 1.001x vs 0.689x (2 threads),
pan 0.999x vs 1.199x, HoloLens 0.963x vs 1.075x; a held-out room walk (travel 10 %, seed 8): COLMAP's
model 6.2x the truth (0.77 px, every depth 0.37x) against a calibration of 1.30x."""


def disagrees(rec, reference: dict | None) -> str | None:
    """Why ``rec``'s focal lengths contradict the self-calibrated ``reference`` (camera id -> px) by
    more than CALIBRATION_SPAN, or None."""
    for i, f in (reference or {}).items():
        if i in rec.cameras:
            c = rec.cameras[i]
            k = float(c.params[c.focal_length_idxs()[0]]) / f
            if not 1 / CALIBRATION_SPAN <= k <= CALIBRATION_SPAN:
                return f"focal length {k:.2f}x the one the image pairs' fundamental matrices give"
    return None


def _map_held(database: str, folder: Path, focal: dict, remap, tag: str):
    """Map a copy of the database with the focal lengths ``focal`` (camera id -> px) held
    (``remap(db)``), then refined (:func:`.refine.refined`)."""
    copy = folder / f"{tag}.db"
    shutil.copy2(database, copy)
    try:
        set_focal(str(copy), focal)
        r = remap(str(copy))
    finally:
        copy.unlink(missing_ok=True)
    return refined(r)


def strided(names: list[str], max_images: int) -> list[str] | None:
    """Every k-th of the (file-ordered) image names, k the smallest power of two that leaves at most
    ``max_images``; None when all fit. A power of two, because COLMAP's sequential matcher pairs
    frames 1, 2, 4, ... apart: the kept frames are then still paired 1, 2, 4, ... apart among
    themselves; and a stride keeps the whole path, so its parallax, where a window would not."""
    if len(names) <= max_images:
        return None
    k = 2 ** int(np.ceil(np.log2(len(names) / max_images)))
    return names[::k]


def _agree(tried: list[dict], n_images: int, focal_tol: float = 0.01, error_tol: float = 0.05) -> bool:
    """COLMAP's free start and the calibrated, held one reached the same model: every image
    registered by both, focal lengths within 1 %, errors within 5 %. Measured (`--threads 1`): they
    agreed on straight-s2 and the fast walk, where every other start found that model too, and
    disagreed on every walk where a free start was wrong (straight 1.29x/1.00x, pan 1.00x/1.20x, the
    HoloLens video 0.95x/0.99x)."""
    got = {t["start"]: t for t in tried}
    if ("colmap" not in got or "calibrated" not in got
            or any("implausible" in got[k] for k in ("colmap", "calibrated"))):
        return False
    a, b = got["colmap"], got["calibrated"]
    return (a["registered"] == b["registered"] == n_images and abs(a["focal"] / b["focal"] - 1) < focal_tol
            and abs(a["error"] / b["error"] - 1) < error_tol)


def _focals(database: str) -> dict:
    import pycolmap

    db = pycolmap.Database.open(database)
    try:
        return {c.camera_id: float(c.params[c.focal_length_idxs()[0]]) for c in db.read_all_cameras()}
    finally:
        db.close()
