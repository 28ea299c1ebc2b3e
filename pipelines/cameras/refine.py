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


def implausible(rec, sizes: dict) -> str | None:
    """Why ``rec`` cannot be the cameras' model, or None: no 3D point left (a start that registered
    images and lost every point in the final filter), or a focal length outside FOCAL_RANGE x the
    longest side, for the cameras in ``sizes`` (camera id -> longest side: those without a prior)."""
    if rec.num_points3D() == 0:
        return "no 3D points"
    for i, c in rec.cameras.items():
        if i in sizes:
            f = float(c.params[c.focal_length_idxs()[0]]) / sizes[i]
            if not FOCAL_RANGE[0] <= f <= FOCAL_RANGE[1]:
                return f"focal length {f:.2f}x the image side (field of view {np.degrees(2 * np.arctan(0.5 / f)):.0f} deg)"
    return None


def free_sizes(database: str) -> dict:
    """Camera id -> longest image side, for the cameras without a focal-length prior (EXIF, --intrinsics)."""
    import pycolmap

    db = pycolmap.Database.open(database)
    try:
        return {c.camera_id: max(c.width, c.height) for c in db.read_all_cameras() if not c.has_prior_focal_length}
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


def never_degenerate(best, starts: dict | None, sizes: dict, advice: str = "give the camera with --intrinsics "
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
    return (r if keep else rec), {"kept": bool(keep), "error_held": round(held, 4), "error_after": round(err, 4),
                                  "points_after": r.num_points3D()}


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
