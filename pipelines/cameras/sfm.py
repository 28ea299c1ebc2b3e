"""`gomvs sfm`: photos -> calibrated PINHOLE cameras, view pairs and depth ranges (MVSNet layout).

Steps (pycolmap, CPU, each in a child process: :mod:`pipelines.cameras.colmap_worker`):
  1. features   SIFT extraction; EXIF focal lengths become COLMAP's prior when present, known
                intrinsics (``intrinsics``) make a fixed PINHOLE camera.
  2. matches    exhaustive up to ``exhaustive_max`` images, else retrieval (visual words + name
                order neighbours); ``matcher`` overrides.
  3. mapping    incremental (default) or global (GLOMAP); the largest model is kept; a video-like
                model (little parallax) is mapped again from other focal lengths (:mod:`.mapping`).
  4. undistort  to PINHOLE, images renamed XXXXXXXX.jpg|png (``sfm/names.json`` maps them back).
  5. select     source views and depth ranges from the sparse points (:mod:`pipelines.cameras.view_selection`).

The stage is cached as a whole (key = options + image contents), and inside it step by step
(:mod:`.sfm_steps`): ``sfm/steps.json`` keeps each step's key, so a changed option reruns only the
steps after the first one it affects (e.g. ``num_src`` reruns only the selection; the database is
reused).
"""

from __future__ import annotations

import json
import shutil
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Literal

from .. import log
from ..errors import GomvsError
from ..io import IMAGE_EXTS, read_image
from ..workspace import StageResult, Workspace, exclusive
from .import_scene import fingerprint, write_model_scene
from .orientation import exif_orientation, upright_folder
from .sfm_steps import (  # noqa: F401  (FOCAL_STARTS_RULE, step_keys: the steps' plan, read by tests and tools)
    FOCAL_STARTS_RULE,
    KNOWN_CAMERA_RULE,
    MAPPING_RECORD,
    _clean,
    _read_record,
    _write_record,
    reuse_steps,
    staged_steps,
    step_keys,
)
from .view_selection import SelectionConf

MIN_IMAGES = 2
_SIGNATURES = (b"\xff\xd8", b"\x89PNG", b"II*\x00", b"MM\x00*", b"BM")


@dataclass(frozen=True)
class SfmConf:
    """Options of `gomvs sfm` (all but ``images`` and ``num_threads`` are part of the cache key)."""

    images: Path | None = None
    """Folder of photos. Not in the key itself: the photos' names and contents are."""
    matcher: Literal["auto", "exhaustive", "sequential", "retrieval"] = "auto"
    """Pair generation: auto = exhaustive up to ``exhaustive_max`` images, retrieval above."""
    exhaustive_max: int = 50
    """Largest image count that auto matches exhaustively."""
    overlap: int = 10
    """Sequential: frames 1, 2, 4, ... 2^(overlap-1) later in file-name order matched with each
    (COLMAP's quadratic overlap: wider baselines for the same count); retrieval: the next ones."""
    retrieval_k: int = 20
    """Retrieval: most similar images matched with each image."""
    mapper: Literal["incremental", "global"] = "incremental"
    """Incremental (COLMAP) or global (GLOMAP) mapping."""
    camera_model: str = "SIMPLE_RADIAL"
    """COLMAP camera model for unknown intrinsics (any model undistort_images supports)."""
    camera_mode: Literal["auto", "single", "per-image"] = "auto"
    """auto = one shared camera when all images have the same size, else one per image."""
    intrinsics: tuple[float, float, float, float] | None = None
    """Known fx, fy, cx, cy at the photos' resolution: a fixed PINHOLE camera shared by all."""
    refine_intrinsics: Literal["none", "focal", "focal+principal-point"] = "none"
    """With ``intrinsics``: "none" holds the given camera; "focal" takes it as a start and refines
    its focal length (COLMAP's refine_focal_length; fx, fy scaled together for square pixels),
    "focal+principal-point" the principal point too
    (refine_principal_point). The given and refined cameras are in the manifest."""
    max_features: int = 8192
    """SIFT features per image."""
    peak_threshold: float = 0.002
    """SIFT detection threshold. Lower than COLMAP's 0.0067: small or smooth images get enough
    features for sub-0.1 degree poses; large photos hit ``max_features`` first anyway."""
    max_image_size: int = 3200
    """Longest side used for feature extraction (COLMAP downscales larger images)."""
    max_size: int = -1
    """Longest side of the undistorted workspace images (-1 keeps the photos' size)."""
    seed: int = 0
    """Random seed for COLMAP (RANSAC, mapping) and retrieval."""
    selection: SelectionConf = field(default_factory=SelectionConf)
    """Source views and depth ranges."""
    repeatable: bool = True
    """The same photos give the same cameras at any ``num_threads`` (:mod:`.repeatable`: image ids in
    name order, RANSAC seeded per pair, mapping on one thread up to 40 images); False: COLMAP's
    thread-timing-dependent order (a weak-parallax video's model could change from run to run)."""
    num_threads: int = -1
    """COLMAP threads (-1: all cores)."""


# ----------------------------------------------------------------------------------------- inputs
def list_inputs(folder: Path) -> list[Path]:
    """Image files in ``folder`` (by extension); one-line errors for a missing or empty folder."""
    folder = Path(folder).expanduser()
    if not folder.exists():
        raise GomvsError(f"{folder}: image folder not found")
    if not folder.is_dir():
        raise GomvsError(f"{folder}: not a folder; give the folder that holds the photos")
    files = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTS)
    if not files:
        raise GomvsError(f"{folder}: no images (.jpg, .png, .tif, .bmp) in the folder; put the photos there")
    return files


def check_images(files: list[Path]) -> tuple[list[Path], dict[str, tuple[int, int]], list[str]]:
    """Decode every image. A file that is not an image at all is an error (misnamed or a stray file);
    a truncated or corrupt image is skipped (returned in the third list, for a warning) as long as
    enough remain."""
    good, sizes, bad = [], {}, []
    for p in log.track(files, "checking images"):
        with open(p, "rb") as f:
            head = f.read(8)
        if not head.startswith(_SIGNATURES):
            raise GomvsError(f"{p}: not an image file (no JPEG/PNG/TIFF/BMP signature); remove or convert it")
        try:
            img = read_image(p)
        except GomvsError as e:
            bad.append(str(e))
            continue
        good.append(p)
        sizes[p.name] = (img.shape[1], img.shape[0])
    if len(good) < MIN_IMAGES:
        why = f"; skipped: {bad[0]}" if bad else ""
        raise GomvsError(f"{files[0].parent}: {len(good)} readable image(s), SfM needs at least {MIN_IMAGES} "
                         f"overlapping photos{why}")
    return good, sizes, bad


# ----------------------------------------------------------------------------------------- warnings
REFINED_FOCAL_WARN = 0.1
"""A refined given camera whose focal length moved more than this (10 %) is warned about: a
calibration is rarely that far off; the images may not constrain it (a short, forward path)."""


# ----------------------------------------------------------------------------------------- stage
def _colmap_intrinsics(k: tuple[float, float, float, float] | None) -> list[float] | None:
    """fx, fy, cx, cy in the workspace convention (pixel centres at integers, as OpenCV) -> COLMAP's (+0.5)."""
    return None if k is None else [k[0], k[1], k[2] + 0.5, k[3] + 0.5]


def _options(conf: SfmConf, inputs: str, camera_mode: str, matcher: str) -> dict:
    d = asdict(conf)
    d.pop("num_threads")
    d.pop("images")
    if d["refine_intrinsics"] == "none":  # the default: workspaces mapped before the option keep their key
        d.pop("refine_intrinsics")
    if not d["repeatable"]:  # the old behaviour keeps the old key
        d.pop("repeatable")
    # "distortion": lens distortion is decided after mapping (mapping.decide_distortion), "focal
    # starts": weak-parallax models are mapped again from a self-calibrated focal length and others
    # (mapping.focal_starts);
    # recorded so that workspaces mapped by the older rules are mapped again
    return {**d, "source": "sfm", "inputs": inputs, "camera_mode": camera_mode, "matcher": matcher,
            "distortion": "decided after mapping",
            "focal_starts": FOCAL_STARTS_RULE + (f", {KNOWN_CAMERA_RULE}" if conf.intrinsics else "")}


def _check_conf(conf: SfmConf) -> None:
    if conf.max_features < 16 or conf.peak_threshold <= 0:
        raise GomvsError("--max-features must be >= 16 and --peak-threshold > 0")
    if conf.refine_intrinsics != "none" and not conf.intrinsics:
        raise GomvsError("--refine-intrinsics refines a given camera: give it with --intrinsics fx,fy,cx,cy "
                         "(without a camera the focal length is found and refined anyway)")


def _check_camera_model(conf: SfmConf) -> None:
    """After the cache check: loading pycolmap costs more than a whole cache hit."""
    import pycolmap

    models = [m for m in pycolmap.CameraModelId.__members__ if m not in ("INVALID", "EQUIRECTANGULAR")]
    if conf.camera_model not in models:
        raise GomvsError(f"--camera-model {conf.camera_model}: not a COLMAP camera model; use one of {', '.join(models)}")


@exclusive
def run(ws: Workspace, conf: SfmConf, force: bool = False) -> StageResult:
    """Run SfM on the photos in ``conf.images`` into ``ws``: ran (and the manifest) or cached."""
    timer = log.Timer()
    _check_conf(conf)
    if conf.images is None:
        raise GomvsError("no image folder given")
    images = Path(conf.images).expanduser().absolute()
    verbose = log.verbose()
    files = list_inputs(images)
    layout = ws.plan_layout([images])  # never write where the photos are (one line if we cannot avoid it)
    inputs = fingerprint(files, images)
    if len(files) < MIN_IMAGES:
        raise GomvsError(f"{images}: only {len(files)} image; SfM needs at least {MIN_IMAGES} overlapping photos")
    matcher = conf.matcher if conf.matcher != "auto" else (
        "exhaustive" if len(files) <= conf.exhaustive_max else "retrieval")
    # The camera mode depends on image sizes, which need decoding; a cache hit must not pay for
    # that, so the hit test tries both resolutions of "auto" first.
    modes = [conf.camera_mode] if conf.camera_mode != "auto" else ["single", "per-image"]
    if conf.intrinsics:
        modes = ["single"]
    for mode in modes:
        if not force and ws.cached("sfm", _options(conf, inputs, mode, matcher), {}):
            ws.ensure_writable()
            ws.tidy("sfm", ws.manifest("sfm")["key"])
            log.summary("sfm", "cache hit, nothing to do", timer.elapsed, str(ws.root))
            return ws.hit("sfm")
    _check_camera_model(conf)
    good, sizes, skipped = check_images(files)
    same_size = len(set(sizes.values())) == 1
    mode = conf.camera_mode if conf.camera_mode != "auto" else ("single" if same_size else "per-image")
    if conf.intrinsics and not same_size:
        raise GomvsError(f"{images}: --intrinsics needs photos of one size, found {sorted(set(sizes.values()))}")
    options = _options(conf, inputs, mode, matcher)
    run_ = ws.begin("sfm", options, {}, force, layout=layout, protect=[images])
    if run_ is None:
        log.summary("sfm", "cache hit, nothing to do", timer.elapsed, str(ws.root))
        return ws.hit("sfm")
    for msg in skipped:  # after begin(): an unwritable workspace is the one error line
        log.warn(f"skipped: {msg}")
    # A failed or interrupted run keeps its staging folder: the COLMAP steps it finished
    # (sfm/progress.json) are resumed by the next run with the same options, and COLMAP's log,
    # which every error line names, stays there (it becomes WS/sfm/colmap.log on success).
    log_path = run_.out("sfm", "colmap.log")
    info = _run_steps(ws, run_, images, [p.name for p in good], conf, mode, matcher, inputs, log_path, verbose)
    result = run_.commit(info)
    log.summary("sfm", f"{info['registered']}/{len(files)} images registered, {info['points']} points, "
                f"{info['views']} views", timer.elapsed, str(ws.root))
    return result


def _run_steps(ws, run_, images: Path, names: list[str], conf: SfmConf, mode: str, matcher: str, inputs: str,
               log_path: Path, verbose: bool) -> dict:
    from .colmap_worker import run_isolated as _isolated

    seconds: dict[str, float] = {}

    def run_isolated(job, *args, **kwargs):  # times each step for the manifest
        t = log.Timer()
        try:
            return _isolated(job, *args, **kwargs)
        finally:
            seconds[job.replace("_job", "")] = round(t.elapsed, 2)

    sfm_dir = run_.out("sfm", "x").parent
    keys = step_keys(conf, inputs, mode, matcher)
    progress = sfm_dir / "progress.json"
    reused = staged_steps(progress, keys)  # finished by an interrupted run with these options
    if not reused:
        _clean(sfm_dir, ["database.db", "sparse_raw", "undistorted", MAPPING_RECORD])
        reused = reuse_steps(ws, sfm_dir, keys)
    if reused:
        log.logger.info(f"sfm: reusing finished COLMAP steps: {', '.join(reused)}")

    def finished(step: str) -> None:  # recorded after each step, so an interruption resumes here
        done = staged_steps(progress, keys) or list(reused)
        progress.write_text(json.dumps({s: keys[s] for s in [*done, step]}) + "\n")

    rotated = [n for n in names if exif_orientation(images / n) != 1]
    if rotated:
        log.logger.info(f"{len(rotated)} photo(s) carry an EXIF rotation (e.g. {rotated[0]}); COLMAP gets upright copies")
        images = upright_folder(images, names, rotated, sfm_dir / "upright")
    db = str(sfm_dir / "database.db")
    common = {"num_threads": conf.num_threads}
    stats: dict = {}
    if "features" not in reused:
        _clean(sfm_dir, ["database.db", "database.db-wal", "database.db-shm"])
        with log.status(f"extracting SIFT features from {len(names)} images"):
            stats["features"] = run_isolated(
                "features_job", log_path, verbose, database=db, image_dir=str(images), image_names=names,
                camera_model="PINHOLE" if conf.intrinsics else conf.camera_model, camera_mode=mode,
                intrinsics=_colmap_intrinsics(conf.intrinsics), max_features=conf.max_features,
                peak_threshold=conf.peak_threshold, max_image_size=conf.max_image_size, seed=conf.seed, **common,
                repeatable=conf.repeatable)
        empty = stats["features"]["images_without_keypoints"]
        if empty > len(names) - MIN_IMAGES:
            raise GomvsError(f"{images}: no features found in {empty} of {len(names)} images "
                             "(blank or textureless?); SfM cannot register them")
        finished("features")
    if "matches" not in reused:
        with log.status(f"matching ({matcher})"):
            stats["matches"] = run_isolated(
                "matching_job", log_path, verbose, database=db, method=matcher, seed=conf.seed,
                overlap=conf.overlap, retrieval_k=conf.retrieval_k, pairs_path=str(sfm_dir / "pairs.txt"),
                clear="features" in reused, repeatable=conf.repeatable, **common)
        if stats["matches"]["verified_pairs"] == 0:
            raise GomvsError(f"{images}: no two images share enough features (0 verified pairs); "
                             "SfM registers nothing; take overlapping photos of one scene")
        finished("matches")
    if "mapping" not in reused:
        _clean(sfm_dir, ["sparse_raw", "sparse_raw.try", MAPPING_RECORD])
        with log.status(f"mapping ({conf.mapper})"):
            stats["mapping"] = run_isolated(
                "mapping_job", log_path, verbose, database=db, image_dir=str(images),
                output=str(sfm_dir / "sparse_raw"), mapper=conf.mapper, fixed_intrinsics=bool(conf.intrinsics),
                seed=conf.seed, refine=conf.refine_intrinsics, repeatable=conf.repeatable, **common)
        _write_record(sfm_dir, stats["mapping"])
        finished("mapping")
        m = stats["mapping"]
        if m["registered"] < m["images"]:
            log.warn(f"SfM registered {m['registered']} of {m['images']} images; the others are left out")
    else:  # reused: its record goes on into this run's manifest
        stats["mapping"] = {**_read_record(sfm_dir), "reused": True}
    warnings = camera_warnings(stats["mapping"])
    for w in warnings:
        log.warn(w)
    if "undistort" not in reused:
        _clean(sfm_dir, ["undistorted"])
        with log.status("undistorting to PINHOLE"):
            run_isolated("undistort_job", log_path, verbose, model=str(sfm_dir / "sparse_raw"),
                         image_dir=str(images), output=str(sfm_dir / "undistorted"),
                         max_image_size=conf.max_size, **common)
        finished("undistort")
    import pycolmap

    rec = pycolmap.Reconstruction(str(sfm_dir / "undistorted" / "sparse"))
    _clean(run_.dir, ["images", "cams", "pair.txt"])  # an interrupted try may have written some
    info = write_model_scene(run_, rec, sfm_dir / "undistorted" / "images", conf.selection, link=True)
    (sfm_dir / "steps.json").write_text(json.dumps(keys, indent=1) + "\n")
    progress.unlink(missing_ok=True)
    _clean(sfm_dir, ["upright"])  # links to the photos: nothing after undistortion reads them
    for junk in ("stereo", "run-colmap-geometric.sh", "run-colmap-photometric.sh"):
        p = sfm_dir / "undistorted" / junk
        shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)
    registered = {rec.image(i).name for i in rec.reg_image_ids()}
    return {**info, "registered": len(registered), "images": len(names),
            "unregistered": sorted(set(names) - registered), "reused_steps": reused, "steps": stats, "step_seconds": seconds,
            "reprojection_error": float(rec.compute_mean_reprojection_error()), "warnings": warnings}


def camera_warnings(mapping: dict) -> list[str]:
    """What the user of these cameras must know (warned, and kept in the manifest's ``warnings``):
    a focal length (so a depth scale) the images do not fix, or a given camera refined far from itself."""
    out = []
    unreliable = (mapping.get("focal_starts") or {}).get("unreliable")
    cam = mapping.get("camera") or {}
    refined = cam.get("refine", "none") != "none"
    if unreliable:
        out.append(f"SfM: {unreliable}; " + ("hold a camera you trust (drop --refine-intrinsics)" if refined else
                                             "give the camera with --intrinsics fx,fy,cx,cy, or use frames taken "
                                             "further apart"))
    if refined and abs(cam.get("focal_ratio", 1.0) - 1) > REFINED_FOCAL_WARN:
        out.append(f"SfM: --refine-intrinsics moved the focal length {100 * (cam['focal_ratio'] - 1):+.1f} % from "
                   "the given one (fx, fy, cx, cy now " + ", ".join(f"{v:g}" for v in cam["final"][0]) + "); "
                   "check the given camera, or hold it (drop --refine-intrinsics)")
    return out
