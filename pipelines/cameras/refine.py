"""Checks of a mapped model, and steps after incremental mapping that may leave its model for a
better one, each kept only when it explains the observations clearly better (run in the COLMAP child
process, :mod:`.mapping`)."""

from __future__ import annotations

import numpy as np

from ..errors import GomvsError

FOCAL_RANGE = (0.25, 8.0)
"""Focal lengths a camera can have, x the longest image side: fields of view from about 127 deg (past
a fisheye's usable edge) down to about 7 deg (a long telephoto). A model outside is degenerate: on a
held-out slow street walk (travel 10 % of the distance) the only full model from the first starts had
f 0.18x the side (0.17x the truth) and every depth 0.12x, at a higher error than the right one."""


BA_THREADS = [-1]
"""COLMAP threads of the bundle adjustments here (one item, set by :func:`.mapping.mapping_job` in its
child process: one thread where mapping must not depend on thread timing, :mod:`.repeatable`)."""


def ba_options():
    """COLMAP's bundle adjustment options, on BA_THREADS threads."""
    import pycolmap

    ba = pycolmap.BundleAdjustmentOptions()
    ba.ceres.solver_options.num_threads = BA_THREADS[0]
    return ba


def parallax(rec) -> float:
    """Median over the model's points of the widest angle between two of the rays that see it
    (degrees): what the camera path lets triangulation work with."""
    centres = {i: np.asarray(rec.image(i).projection_center()) for i in rec.reg_image_ids()}
    angles = []
    for p in rec.points3D.values():
        ids = sorted({e.image_id for e in p.track.elements})
        if len(ids) < 2:
            continue
        rays = np.array([centres[i] for i in ids]) - p.xyz
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        angles.append(np.degrees(np.arccos(np.clip((rays @ rays.T).min(), -1.0, 1.0))))
    return float(np.median(angles)) if angles else 0.0


MIN_POINTS_PER_IMAGE = 3
"""Fewest 3D points per registered image a model can stand on: a held-out slow street walk (travel
10 %, seed 14) gave, from every start, models of 3-8 frames with 0-2 points (error ~0 px), one of
which was kept and then failed at the depth ranges; right models here have 80-200 points per image."""


def implausible(rec, sizes: dict) -> str | None:
    """Why ``rec`` cannot be the cameras' model, or None: (almost) no 3D point left (a start that
    registered images and lost nearly every point in the final filter: MIN_POINTS_PER_IMAGE), or a
    focal length outside FOCAL_RANGE x the longest side, for the cameras in ``sizes`` (camera id ->
    longest side: those without a prior)."""
    if rec.num_points3D() == 0:
        return "no 3D points"
    if rec.num_points3D() < MIN_POINTS_PER_IMAGE * rec.num_reg_images():
        return f"{rec.num_points3D()} 3D points for {rec.num_reg_images()} images"
    for i, c in rec.cameras.items():
        if i in sizes:
            f = float(c.params[c.focal_length_idxs()[0]]) / sizes[i]
            if not FOCAL_RANGE[0] <= f <= FOCAL_RANGE[1]:
                return (f"focal length {f:.2f}x the image side "
                        f"(field of view {np.degrees(2 * np.arctan(0.5 / f)):.0f} deg)")
    return None


def free_sizes(database: str) -> dict:
    """Camera id -> longest image side, for the cameras without a focal-length prior (EXIF, --intrinsics)."""
    import pycolmap

    db = pycolmap.Database.open(database)
    try:
        return {c.camera_id: max(c.width, c.height) for c in db.read_all_cameras()
                if not c.has_prior_focal_length}
    finally:
        db.close()


def set_focal(database: str, focal: dict) -> None:
    """Set the focal length(s) of the cameras named in ``focal`` (camera id -> px) in a database."""
    import pycolmap

    db = pycolmap.Database.open(database)
    try:
        for cam in db.read_all_cameras():
            if cam.camera_id in focal:
                p = np.array(cam.params)
                p[cam.focal_length_idxs()] = focal[cam.camera_id]
                cam.params = p
                db.update_camera(cam)
    finally:
        db.close()


def never_degenerate(best, starts: dict | None, sizes: dict,
                     advice: str = "give the camera with --intrinsics "
                     "fx,fy,cx,cy, or use frames taken further apart") -> None:
    """One error line rather than a degenerate model kept, or 'no first pair' said where mapping did
    make models but every one was degenerate; ``advice`` ends it."""
    why = None if best is None else implausible(best, sizes)
    if best is None and starts is not None:
        seen = sorted((t for t in starts["tried"] + starts.get("tried_at_16_deg", []) if "implausible" in t),
                      key=lambda t: ("focal" not in t["implausible"], -t["registered"]))
        why = seen[0]["implausible"] if seen else None
    if why is not None:
        raise GomvsError(f"SfM made only degenerate models (the best: {why}); the camera path is too short "
                         f"to find the focal length from: {advice}")


def refined(r):
    """A model mapped with its focal length held, after one bundle adjustment that frees it
    (principal point and distortion held); None stays None."""
    import pycolmap

    if r is not None:
        ba = ba_options()
        ba.refine_focal_length, ba.refine_principal_point, ba.refine_extra_params = True, False, False
        pycolmap.bundle_adjustment(r, ba)
    return r


def with_camera(rec, params: dict):
    """``rec`` with each camera's parameters set to ``params`` (camera id -> COLMAP params) and held in
    a bundle adjustment; then the mapper's filter (4 px, 1.5 deg, negative depth) and one more."""
    import pycolmap

    r = pycolmap.Reconstruction(rec)
    for i, c in r.cameras.items():
        c.params = params[i]
    ba = ba_options()
    ba.refine_focal_length = ba.refine_principal_point = ba.refine_extra_params = False
    pycolmap.bundle_adjustment(r, ba)
    _filter(r)
    pycolmap.bundle_adjustment(r, ba)
    return r


def _filter(r) -> None:
    """The mapper's own filter: observations behind a camera, points over 4 px or under 1.5 deg."""
    import pycolmap

    mapper = pycolmap.IncrementalPipelineOptions().mapper
    om = pycolmap.ObservationManager(r)
    om.filter_observations_with_negative_depth()
    om.filter_all_points3D(mapper.filter_max_reproj_error, mapper.filter_min_tri_angle)


def escape_via_principal_point(rec, min_gain: float = 0.1):
    """Leave a wrong structure that the focal length alone cannot leave: one bundle adjustment with
    the principal point free too, then the principal point put back where it was (held, as COLMAP
    holds it: images rarely constrain it) and a second one; points left over 4 px or under 1.5 deg
    (the mapper's own filter) or behind a camera are dropped, and the model is kept only if its
    mean reprojection error is ``min_gain`` (10 %) lower, as :func:`decide_distortion` decides.

    Why: on a slow walk (travel 8 % of the distance) every focal start ended in one wrong model
    (f 1.15x, every depth 0.72-0.77x, 0.315 px), and with the true camera given mapping found no
    first pair at all. The free principal point gives bundle adjustment a way out of that model
    (it moved 40 px, then f 0.99x); held again, the model settles at f 1.004x, depth 0.993-0.994x,
    0.168 px. On the straight, curved, panning and fast walks and the HoloLens video, whose models
    were right, it came back to the same model (errors equal to 4 digits). Returns (model, record)."""
    import pycolmap

    held = float(rec.compute_mean_reprojection_error())
    r = pycolmap.Reconstruction(rec)
    where = {i: np.array(c.params)[c.principal_point_idxs()] for i, c in r.cameras.items()}
    ba = ba_options()
    ba.refine_focal_length, ba.refine_principal_point, ba.refine_extra_params = True, True, False
    pycolmap.bundle_adjustment(r, ba)
    for i, c in r.cameras.items():
        p = np.array(c.params)
        p[c.principal_point_idxs()] = where[i]
        c.params = p
    ba.refine_principal_point = False
    pycolmap.bundle_adjustment(r, ba)
    _filter(r)
    pycolmap.bundle_adjustment(r, ba)
    err = float(r.compute_mean_reprojection_error())
    keep = r.num_reg_images() == rec.num_reg_images() and err < (1 - min_gain) * held
    return (r if keep else rec), {"kept": bool(keep), "error_held": round(held, 4),
                                  "error_after": round(err, 4), "points_after": r.num_points3D()}


def decide_distortion(rec, min_gain: float = 0.1):
    """Free the distortion parameters of a model mapped with them held at zero, in one global
    bundle adjustment, and keep them only if they lower the mean reprojection error by at least
    ``min_gain`` (10 %): a real lens distortion explains a clear share of the residual, a
    distortion that only trades against the focal length (forward motion) does not.
    Returns (model, {"kept", "error_held", "error_free", "params"})."""
    import pycolmap

    if not any(len(c.extra_params_idxs()) for c in rec.cameras.values()):
        return rec, None
    held = float(rec.compute_mean_reprojection_error())
    free = pycolmap.Reconstruction(rec)
    o = ba_options()
    o.refine_extra_params = True
    o.refine_focal_length = True
    o.refine_principal_point = False
    pycolmap.bundle_adjustment(free, o)
    err = float(free.compute_mean_reprojection_error())
    keep = err < (1 - min_gain) * held
    out = free if keep else rec
    return out, {"kept": bool(keep), "error_held": held, "error_free": err,
                 "params": [list(map(float, c.params)) for c in free.cameras.values()]}


UNRELIABLE_EPIPOLAR = 0.1
"""Below this share of verified image pairs with a fundamental matrix (the rest explained by a
homography), a weak-parallax model's focal length and depth scale are flagged as not fixed by the
images (:func:`unreliable_focal`). Measured (`--threads 1`): the straight walk, 6 of 33 pairs, is
self-calibrated from them (f 1.000x); on every slower walk (travel 8-12 % of the distance: slow,
slow-s2, slow-street, slow-street-s4, slow-pan-s7) it is 0 of 33, and the focal starts found the
right model on three, f 1.006x with depth 0.96x on one, and f 1.18x with depth 0.58x on the last."""


def unreliable_focal(parallax_deg: float, epipolar: int, verified: int) -> str | None:
    """Why a weak-parallax model's focal length (hence its depth scale) is not fixed by the images,
    or None: too few image pairs have a fundamental matrix (UNRELIABLE_EPIPOLAR) for self-calibration,
    so the focal length comes only from which start mapping settled in, and a wrong structure can
    keep a wrong one at a low error (a held-out panning walk: f 1.18x, every depth 0.58x)."""
    if verified == 0 or epipolar >= UNRELIABLE_EPIPOLAR * verified:
        return None
    return (f"low parallax ({parallax_deg:.1f} deg median ray angle; {epipolar} of {verified} image "
            "pairs with a fundamental matrix, the rest explained by a homography): the focal length and "
            "depth scale are not fixed by the images and may be wrong")


REJECTED = 1.5
"""A start's model at another focal length (RIVAL_FOCAL) is rejected by the images when its mean
reprojection error is this many times the kept model's: the same model's error varies by under 2 %
between starts; measured (`--threads 1`) on walks whose pairs are all homographies: right models
beat their rivals at other focal lengths by 1.9-2.9x (curved 1.27x f at 2.9x the error, slow-pan-s10
1.03x at 1.9x, straight-s12 1.06x at 2.9x), the wrong slow-pan-s7 model only by 1.02x (f 0.55x its own)."""

RIVAL_FOCAL = 0.02
"""Focal lengths this far apart (2 %) are different answers; the same model reached from two starts
lies within 0.5 %."""


def rivals_rejected(best, starts: dict, sizes: dict) -> str | None:
    """Why the images fix the focal length although no pair has a fundamental matrix, or None: every
    plausible model the starts reached (as many frames as ``best``) at another focal length has
    REJECTED times its error or more, and there is at least one. Then the low-parallax warning
    (:func:`unreliable_focal`) is not given: the images chose between the focal lengths. None where
    a model at another focal length explains them nearly as well (a held-out panning walk: f 1.18x
    at 0.348 px, another start f 0.65x at 0.356), or where no other focal length was reached."""
    if not sizes:
        return None
    f = float(np.median([float(c.params[c.focal_length_idxs()[0]]) / sizes[i]
                         for i, c in best.cameras.items() if i in sizes]))
    err, n = float(best.compute_mean_reprojection_error()), best.num_reg_images()
    rivals = [t for t in starts["tried"] + starts.get("tried_at_16_deg", [])
              if "implausible" not in t and t["registered"] == n and abs(t["focal"] / f - 1) >= RIVAL_FOCAL]
    if not rivals or any(t["error"] < REJECTED * err for t in rivals):
        return None
    worst = min(rivals, key=lambda t: t["error"])
    return (f"{len(rivals)} model(s) at other focal lengths rejected by the images (the closest: "
            f"{worst['focal'] / f:.2f}x the focal length at {worst['error'] / err:.1f}x the error)")
