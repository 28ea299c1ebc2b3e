"""COLMAP work (pycolmap) run in a child process, so that a C++ abort becomes a clean GomvsError.

pycolmap aborts the whole process on some internal failures (glog CHECKs, e.g. an unsupported
extractor). :func:`run_isolated` runs one job function in a ``spawn``-ed child that writes COLMAP's
log to a file, and turns a child that dies into a one-line error that names the log.

Jobs (module-level functions taking keyword arguments, returning a small picklable dict):
``features_job`` (extraction), ``matching_job`` (exhaustive / sequential / retrieval pairs),
``mapping_job`` (incremental or global, :mod:`pipelines.cameras.mapping`), ``undistort_job`` (to PINHOLE).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import sys
import threading
import time
import traceback
from pathlib import Path

import numpy as np

from ..errors import GomvsError
from .mapping import decide_distortion, mapping_job  # noqa: F401  (jobs are looked up in this module)
from .pose_refine import refine_job  # noqa: F401
from .repeatable import ids_in_name_order, seeded_verification


# ----------------------------------------------------------------------------------------- isolation
def run_isolated(job: str, log_path: Path, verbose: bool = False, **kwargs) -> dict:
    """Run ``<job>(**kwargs)`` of this module in a spawned child; return its result dict."""
    ctx = mp.get_context("spawn")
    recv, send = ctx.Pipe(duplex=False)
    step = job.replace("_job", "")
    proc = ctx.Process(target=_child, args=(send, job, str(log_path), verbose, os.getpid(), kwargs),
                       daemon=True)
    _start_ignoring_sigint(proc)
    send.close()
    try:
        try:
            status, payload = recv.recv()
        except EOFError:
            proc.join()
            _check_disk(Path(log_path), step)
            raise GomvsError(f"COLMAP crashed during {step} (exit code {proc.exitcode}); "
                             f"see its log {log_path}") from None
        proc.join()
    except BaseException:
        if proc.is_alive():
            proc.terminate()
            proc.join(5)
        raise
    finally:
        recv.close()
        _collect_log(Path(log_path))
    if status == "ok":
        return payload
    if status == "user":
        raise GomvsError(f"{payload} (COLMAP's log: {log_path})")
    _check_disk(Path(log_path), step, payload)
    raise GomvsError(f"COLMAP failed during {step}: {payload}; see its log {log_path}")


def _start_ignoring_sigint(proc) -> None:
    """Start the child with Ctrl-C ignored from its first instruction. Ctrl-C reaches the whole
    process group and the parent stops the child itself; _child ignores SIGINT too, but a spawned
    child first starts an interpreter, and a SIGINT then ended it with "Fatal Python error:
    init_import_site" and a traceback on the user's terminal. An ignored SIGINT survives exec, and
    Python keeps it ignored. The parent ignores it only while the child is being started."""
    if threading.current_thread() is not threading.main_thread():
        proc.start()
        return
    before = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        proc.start()
    finally:
        signal.signal(signal.SIGINT, before)


_DISK_FULL = ("no space left", "disk is full", "read-only file system", "disk quota")
MIN_FREE = 16 << 20  # below this, a COLMAP failure is taken for a full disk (its own messages vary:
                     # sqlite says "No registered database factory succeeded" when it cannot create one)


def _check_disk(log_path: Path, step: str, payload: str = "") -> None:
    """Word a failure caused by a full or read-only disk as such (COLMAP rarely says so itself)."""
    folder = log_path.parent
    try:
        st = os.statvfs(folder)
        free, read_only = st.f_bavail * st.f_frsize, bool(st.f_flag & os.ST_RDONLY)
    except OSError:
        return
    if read_only or free < MIN_FREE or any(s in payload.lower() for s in _DISK_FULL):
        what = "read-only" if read_only else f"full ({free >> 10} KiB free)"
        raise GomvsError(f"{folder}: the disk is {what}, so COLMAP stopped during {step}; the workspace's "
                         "earlier results are kept: free disk space (or choose another -w) and rerun the "
                         "same command")


def _collect_log(log_path: Path) -> None:
    """glog appends a timestamp to the destination it is given: fold those files into one log."""
    parts = sorted(log_path.parent.glob(log_path.name + ".part*"))
    try:
        with open(log_path, "ab") as out:
            for p in parts:
                out.write(p.read_bytes())
                p.unlink()
    except OSError:  # a full disk: the log is best effort, the error line says what happened
        pass


def _die_with_parent(parent: int) -> None:
    """A child must not outlive ``gomvs`` (kill -9 leaves no orphan COLMAP using the cores).

    Linux: the kernel sends SIGKILL when the parent dies (prctl PR_SET_PDEATHSIG). Elsewhere a
    watchdog thread polls the parent id. Either way, a parent already gone is checked right after.
    """
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        # PR_SET_PDEATHSIG
        if sys.platform.startswith("linux") and libc.prctl(1, signal.SIGKILL, 0, 0, 0) == 0:
            if os.getppid() != parent:
                os._exit(1)
            return
    except (OSError, AttributeError):
        pass

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(0.2)
        os._exit(1)

    threading.Thread(target=watch, daemon=True).start()


def _quiet_stderr(path: str) -> None:
    """Send the child's stderr (glog's ERROR lines, libjpeg warnings, a Python traceback) to the log,
    so the terminal shows only gomvs' own lines; -v keeps them on the terminal."""
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o666)
    except OSError:
        fd = os.open(os.devnull, os.O_WRONLY)
    os.dup2(fd, 2)
    os.close(fd)


def _child(conn, job: str, log_path: str, verbose: bool, parent: int, kwargs: dict) -> None:
    _die_with_parent(parent)
    # Ctrl-C reaches the whole process group: the parent stops this child itself (terminate), so
    # the child does not print its own KeyboardInterrupt traceback.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        Path(log_path).parent.mkdir(parents=True, exist_ok=True)
    except OSError:
        pass
    if not verbose:
        _quiet_stderr(log_path + ".part~stderr")
    try:
        import pycolmap

        pycolmap.logging.set_log_destination(pycolmap.logging.INFO, log_path + ".part")
        pycolmap.logging.alsologtostderr = bool(verbose)
        pycolmap.logging.minloglevel = 0
        conn.send(("ok", globals()[job](**kwargs)))
    except GomvsError as e:
        conn.send(("user", str(e)))
    except Exception as e:  # pycolmap raises ValueError/RuntimeError with COLMAP's message
        try:
            with open(log_path + ".part~traceback", "a") as f:
                f.write(traceback.format_exc())
        except OSError:  # a full disk: the message below still reaches the parent
            pass
        text = str(e).strip()
        conn.send(("error", f"{e.__class__.__name__}: {text.splitlines()[-1] if text else ''}"))
    finally:
        conn.close()


# ----------------------------------------------------------------------------------------- jobs
def features_job(database: str, image_dir: str, image_names: list[str], camera_model: str, camera_mode: str,
                 intrinsics: list[float] | None, max_features: int, peak_threshold: float,
                 max_image_size: int, num_threads: int, seed: int, repeatable: bool = False) -> dict:
    """SIFT extraction into ``database``; returns how many images got keypoints and EXIF priors.
    ``repeatable``: image ids in file-name order whatever thread finished first (:mod:`.repeatable`)."""
    import pycolmap

    pycolmap.set_random_seed(seed)
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = camera_model
    if intrinsics:
        reader.camera_params = ",".join(f"{v:.10g}" for v in intrinsics)
    ext = pycolmap.FeatureExtractionOptions()
    ext.num_threads = num_threads
    ext.max_image_size = max_image_size
    ext.sift.max_num_features = max_features
    ext.sift.peak_threshold = peak_threshold
    mode = {"single": pycolmap.CameraMode.SINGLE, "per-image": pycolmap.CameraMode.PER_IMAGE}[camera_mode]
    pycolmap.extract_features(database, image_dir, image_names=image_names, camera_mode=mode,
                              reader_options=reader, extraction_options=ext, device=pycolmap.Device.cpu)
    if repeatable:
        ids_in_name_order(database)
    db = pycolmap.Database.open(database)
    try:
        images = db.read_all_images()
        counts = [db.num_keypoints_for_image(im.image_id) for im in images]
        priors = sum(bool(c.has_prior_focal_length) for c in db.read_all_cameras())
    finally:
        db.close()
    return {"images": len(counts), "keypoints_min": int(min(counts, default=0)),
            "keypoints_median": float(np.median(counts)) if counts else 0.0,
            "images_without_keypoints": int(sum(c == 0 for c in counts)), "cameras_with_focal_prior": priors}


def matching_job(database: str, method: str, num_threads: int, seed: int, overlap: int = 10,
                 retrieval_k: int = 20, pairs_path: str | None = None, clear: bool = False,
                 repeatable: bool = False) -> dict:
    """Match and verify. ``retrieval`` matches each image with its ``retrieval_k`` most similar
    images (VLAD of its SIFT descriptors) plus its ``overlap`` neighbours in name order.
    ``repeatable``: each pair's RANSAC seeded, whatever thread verifies it (:mod:`.repeatable`)."""
    import pycolmap

    if clear:  # features reused from an earlier run, matches made with other options
        db = pycolmap.Database.open(database)
        db.clear_matches()
        db.clear_two_view_geometries()
        db.close()
    pycolmap.set_random_seed(seed)
    m = pycolmap.FeatureMatchingOptions()
    m.num_threads = num_threads
    dev = pycolmap.Device.cpu
    v = seeded_verification(seed) if repeatable else pycolmap.TwoViewGeometryOptions()
    if method == "exhaustive":
        pycolmap.match_exhaustive(database, matching_options=m, verification_options=v, device=dev)
    elif method == "sequential":
        p = pycolmap.SequentialPairingOptions()
        p.overlap = overlap
        pycolmap.match_sequential(database, matching_options=m, pairing_options=p, verification_options=v,
                                  device=dev)
    elif method == "retrieval":
        pairs = retrieval_pairs(database, retrieval_k, overlap, seed)
        Path(pairs_path).write_text("".join(f"{a} {b}\n" for a, b in pairs))
        p = pycolmap.ImportedPairingOptions()
        p.match_list_path = pairs_path
        pycolmap.match_image_pairs(database, matching_options=m, pairing_options=p, verification_options=v,
                                   device=dev)
    else:
        raise GomvsError(f"unknown matcher '{method}'; use exhaustive, sequential or retrieval")
    db = pycolmap.Database.open(database)
    try:
        _, geoms = db.read_two_view_geometries()
        verified = sum(len(g.inlier_matches) >= 15 for g in geoms)  # COLMAP's min_num_matches
    finally:
        db.close()
    return {"verified_pairs": int(verified)}


def retrieval_pairs(database: str, k: int, overlap: int, seed: int, words: int = 64,
                    sample: int = 100_000) -> list[tuple[str, str]]:
    """Image pairs by global-descriptor similarity, for sets too large to match exhaustively.

    No vocabulary tree can be downloaded here, so a small codebook is built from the scene's own
    SIFT descriptors (k-means on a sample), and every image becomes a VLAD vector (residuals to the
    nearest centre summed per centre, intra- and power-normalised), compared by cosine. VLAD keeps
    far more of the descriptors than a hard word histogram at this codebook size.
    """
    import cv2
    import pycolmap

    db = pycolmap.Database.open(database)
    try:
        images = sorted(db.read_all_images(), key=lambda im: im.name)
        desc = [np.asarray(db.read_descriptors(im.image_id).data, dtype=np.float32) for im in images]
    finally:
        db.close()
    names = [im.name for im in images]
    rng = np.random.default_rng(seed)
    pool = np.concatenate([d for d in desc if len(d)])
    pool = pool[rng.choice(len(pool), min(sample, len(pool)), replace=False)]
    words = min(words, max(2, len(pool) // 50))
    cv2.setRNGSeed(seed)
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 20, 1e-3)
    _, _, centers = cv2.kmeans(pool, words, None, crit, 1, cv2.KMEANS_PP_CENTERS)
    matcher = cv2.BFMatcher(cv2.NORM_L2)
    vlad = np.zeros((len(names), words * desc[0].shape[1] if desc else 1), np.float32)
    for i, d in enumerate(desc):
        if not len(d):
            continue
        nearest = np.array([m.trainIdx for m in matcher.match(d, centers)])
        v = np.zeros_like(centers)
        np.add.at(v, nearest, d - centers[nearest])
        v /= np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-12)  # intra-normalisation
        v = np.sign(v) * np.sqrt(np.abs(v))  # power law: damps bursty, repeated structure
        vlad[i] = v.ravel() / max(np.linalg.norm(v), 1e-12)
    sim = vlad @ vlad.T
    np.fill_diagonal(sim, -np.inf)
    pairs = set()
    for i in range(len(names)):
        for j in np.argsort(-sim[i])[:k]:
            pairs.add((min(i, j), max(i, j)))
        for j in range(i + 1, min(i + 1 + overlap, len(names))):
            pairs.add((i, j))
    return [(names[i], names[j]) for i, j in sorted(pairs)]


def undistort_job(model: str, image_dir: str, output: str, max_image_size: int, num_threads: int) -> dict:
    """Undistort a model and its images to PINHOLE (``output/images``, ``output/sparse``)."""
    import pycolmap

    opts = pycolmap.UndistortCameraOptions()
    opts.max_image_size = max_image_size
    pycolmap.undistort_images(output, model, image_dir, output_type="COLMAP", undistort_options=opts,
                              num_threads=num_threads)
    return {"output": output}
