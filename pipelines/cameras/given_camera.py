"""Mapping with a given camera (``--intrinsics``), held or, on request, refined (run in the COLMAP
child process, :mod:`.mapping`).

Held (the default) is what `--intrinsics` promises: the camera written is the one given. Refined
(``--refine-intrinsics``, COLMAP's refine_focal_length / refine_principal_point) takes the given camera
as the start of every bundle adjustment and lets the images move it: a recorded calibration is rarely
exact for the frames at hand (the HoloLens video's recorded focal length is 2.7 % longer than the one
its images fit, and held it leaves every depth 1.01-1.06x the sensor's).
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from .refine import _filter, ba_options, implausible, parallax, set_focal, with_camera

REFINE = ("none", "focal", "focal+principal-point")
"""What of a given camera bundle adjustment may move: nothing, fx and fy, or fx, fy and cx, cy."""


SQUARE = 1e-3
"""A given camera with fy/fx within this of 1 has square pixels (as camera sensors do; a recorded
calibration's fx and fy differ by its noise, the HoloLens video's by 1.7e-4): its refinement scales
fx and fy together. Refined apart, forward motion let them drift apart: on the HoloLens video
fx 0.974x, fy 0.965x the recorded ones; on a synthetic walk fx 1.000x, fy 1.007x the truth."""


AGREE = 0.01
"""With the focal length freed, the held structure's moving less than this (1 %) from the given one
means camera and structure agree: no other structure is sought (3 mappings saved). Measured
(`--threads 1`): the straight walk with its true K moved 0.2 % (its right structure); it moved 1.3 %
on the slow street walk seed 4 with its true K, 3.1 % on the HoloLens video with its recorded K and
13 % on the straight walk with K 6 % too long, each a structure that another start improves on."""


def adjusted(rec, params: dict, refine: str):
    """``rec`` with each camera set to ``params`` (camera id -> COLMAP PINHOLE params): held in a
    bundle adjustment (``refine`` "none", :func:`.refine.with_camera`), or refined from there (the
    focal length, and the principal point for "focal+principal-point"; PINHOLE has no distortion),
    the mapper's filter, once more, and then held at the result in :func:`.refine.with_camera`.
    A square-pixel camera (SQUARE) is refined as SIMPLE_PINHOLE (one focal length, fy/fx kept as
    given); others as PINHOLE (fx and fy apart, COLMAP's refine_focal_length)."""
    if refine == "none":
        return with_camera(rec, params)
    import pycolmap

    r = pycolmap.Reconstruction(rec)
    square = {i: abs(p[1] / p[0] - 1) < SQUARE for i, p in params.items()}
    for i, c in r.cameras.items():
        p = np.array(params[i], dtype=float)
        if square[i]:
            c.model, c.params = pycolmap.CameraModelId.SIMPLE_PINHOLE, [np.sqrt(p[0] * p[1]), p[2], p[3]]
        else:
            c.params = p
    ba = ba_options()
    ba.refine_focal_length, ba.refine_principal_point, ba.refine_extra_params = True, refine != "focal", False
    pycolmap.bundle_adjustment(r, ba)
    _filter(r)
    pycolmap.bundle_adjustment(r, ba)
    final = {}
    for i, c in r.cameras.items():
        p, q = np.array(params[i], dtype=float), np.array(c.params)
        if square[i]:  # back to PINHOLE: the given fx, fy scaled by the refined / given focal length
            k = q[0] / np.sqrt(p[0] * p[1])
            final[i] = np.array([k * p[0], k * p[1], q[1], q[2]])
            c.model, c.params = pycolmap.CameraModelId.PINHOLE, final[i]
        else:
            final[i] = q
    return with_camera(r, final)


def given_camera_model(rec, database: str, folder: Path, min_angle: float, remap, starts,
                       refine: str = "none"):
    """The model for a given camera, from ``rec`` (mapped with it held).

    A weak-parallax model (median ray angle under ``min_angle``) mapped with the camera held may sit
    in a wrong structure, and a held camera cannot be started elsewhere. So it is mapped again from
    each focal length in ``starts`` (x the longest side) with the focal length free and the given
    principal point held (``remap(db)``), only to find other structures; in each, the given camera
    is put back and held, or refined from there (:func:`adjusted`), and the model of lowest error
    (most registered images first) is kept, the held mapping's included. Skipped when the held
    structure, its focal length freed, keeps the given one (AGREE). Measured on the HoloLens
    video with its recorded K: held mapping 0.92 px, every depth 0.60-1.22x the sensor's; the 0.6
    start's structure with the recorded K held 0.69 px, depth 1.01-1.06x; refined (focal) 0.684 px,
    f 0.974x the recorded one, depth 0.98-1.03x. A photo set (parallax above ``min_angle``) is
    only adjusted. Returns (model, record: the starts tried, or None for a photo set held)."""
    import pycolmap

    angle = parallax(rec)
    db = pycolmap.Database.open(database)
    try:
        given = {c.camera_id: np.array(c.params) for c in db.read_all_cameras()}
        sides = {c.camera_id: max(c.width, c.height) for c in db.read_all_cameras()}
    finally:
        db.close()
    # a refined camera may wander like a free one: the same bounds (no point; a focal length no camera has)
    bounds = {} if refine == "none" else sides

    def summary(r, start):
        c = next(iter(r.cameras.values()))
        return {"start": start,
                "focal": round(float(c.params[c.focal_length_idxs()[0]]) / sides[c.camera_id], 4),
                "registered": r.num_reg_images(),
                "error": round(float(r.compute_mean_reprojection_error()), 4)}

    best = rec if refine == "none" else adjusted(rec, given, refine)
    if angle >= min_angle:
        return best, None if refine == "none" else {"parallax_deg": round(angle, 2), "chosen": "given",
                                                    "tried": [summary(best, "given")], "known_camera": True}
    tried = [summary(best, "given, held" if refine == "none" else "given")]
    chosen = tried[0]
    # the held structure's own focal length: one adjustment with it free (the refined model itself if asked)
    free = best if refine != "none" else adjusted(rec, given, "focal")
    c = next(iter(free.cameras.values()))
    tried[0]["focal_free"] = round(float(c.params[0]) / sides[c.camera_id], 4)
    moved = abs(float(c.params[0]) / given[c.camera_id][0] - 1)
    stopped = bool(moved < AGREE) and implausible(best, bounds) is None
    if implausible(best, bounds) is not None:
        tried[0]["implausible"] = implausible(best, bounds)
        best, chosen = None, None
    for start in () if stopped else starts:
        copy = folder / f"known-{start}.db"
        shutil.copy2(database, copy)
        set_focal(str(copy), {i: start * side for i, side in sides.items()})
        r = remap(str(copy))
        copy.unlink(missing_ok=True)
        if r is None:
            continue
        free = summary(r, start)["focal"]
        r = adjusted(r, given, refine)
        why = implausible(r, bounds)
        # no 3D point left: COLMAP's error 0 would win the comparison
        if why is not None and refine == "none":
            continue
        tried.append({**summary(r, start), "focal_free": free})
        if why is not None:
            tried[-1]["implausible"] = why
        elif chosen is None or ((tried[-1]["registered"], -tried[-1]["error"])
                                > (chosen["registered"], -chosen["error"])):
            best, chosen = r, tried[-1]
    return best, {"parallax_deg": round(angle, 2), "chosen": None if chosen is None else chosen["start"],
                  "tried": tried, "known_camera": True, "stopped_early": stopped}


def camera_record(given: dict, rec, refine: str) -> dict:
    """The given and the written camera (fx, fy, cx, cy, the workspace convention: pixel centres at
    integers) and their focal-length ratio, for the manifest."""
    out = {"refine": refine, "given": [], "final": []}
    for i, p in sorted(given.items()):
        c = None if rec is None or i not in rec.cameras else rec.cameras[i]
        out["given"].append(_fxfycxcy(p))
        if c is not None:
            out["final"].append(_fxfycxcy(np.array(c.params)))
    if out["final"]:
        out["focal_ratio"] = round(out["final"][0][0] / out["given"][0][0], 5)
    return out


def _fxfycxcy(p) -> list[float]:
    return [round(float(v), 4) for v in (p[0], p[1], p[2] - 0.5, p[3] - 0.5)]  # COLMAP's centres at .5

