"""`gomvs import`: a scene that already has cameras, into the workspace's MVSNet layout.

Two kinds of input:
- MVSNet layout (DTU test, BlendedMVS ``blended_images/``, Tanks and Temples): ``images/``, ``cams/``,
  ``pair.txt`` (or ``cams/pair.txt``). K may sit at another resolution than the images (e.g. K at
  full resolution beside downscaled photos): it is rescaled so that K is at the resolution of the
  image beside it (DESIGN.md). The given pairs and depth ranges are kept; without a pair.txt the
  pairs come from the same score as sfm, on points sampled in the camera frusta.
- A COLMAP sparse model (``cameras``/``images``/``points3D`` as .txt or .bin) and its images, as
  ETH3D ships them: undistorted to PINHOLE when it is not, then the same view selection and depth
  ranges as ``gomvs sfm`` (:mod:`pipelines.cameras.view_selection`).

The workspace stage is "sfm" (its outputs are what sfm writes), with ``source: import`` recorded.
Depth maps made by other tools beside the cameras (the MVSNet family's ``depth_est/``, COLMAP's
``stereo/depth_maps/``) are then recorded as the depth stage (:mod:`.import_depth`); every depth map
is checked before the cameras are committed, so bad maps leave the workspace as it was.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from dataclasses import asdict, dataclass, field
from fractions import Fraction
from pathlib import Path

import numpy as np

from .. import log
from ..errors import GomvsError
from ..io import (
    IMAGE_EXTS,
    Camera,
    numeric_id,
    read_cam,
    read_image,
    read_pair,
    view_name,
    write_cam,
    write_image,
    write_pair,
)
from ..workspace import StageResult, exclusive
from . import import_depth, pose_refine, rolling_shutter
from .view_selection import (
    DEPTH_NUM,
    SelectionConf,
    depth_ranges,
    frustum_points,
    pair_scores,
    reconstruction_arrays,
    select_pairs,
)

MODEL_FILES = ("cameras", "images", "points3D")


@dataclass(frozen=True)
class ImportConf:
    """Options of `gomvs import` (all but ``scene`` and ``num_threads`` are part of the cache key)."""

    scene: Path | None = None
    """The scene folder. Not in the key itself: the names and contents of the files read are."""
    selection: SelectionConf = field(default_factory=SelectionConf)
    """Source views and depth ranges (COLMAP models, and MVSNet scenes without pair.txt)."""
    max_size: int = -1
    """COLMAP models: longest image side after undistortion (-1 keeps the size)."""
    recompute_pairs: bool = False
    """MVSNet layout: recompute pair.txt from the cameras even when the scene has one."""
    num_threads: int = -1
    """Threads for COLMAP's undistortion (not part of the cache key)."""
    depth: bool = True
    """Take in depth maps found beside the cameras as the depth stage (key: the depth stage's)."""
    allow_missing: bool = False
    """Depth maps missing for some views: import (and later fuse) the others instead of failing."""
    refine_poses: bool = False
    """MVSNet layout: bundle-adjust the given poses against the images' own matches, in the given
    units and frame (:mod:`.pose_refine`); for tracker poses (video, AR devices)."""
    refine_intrinsics: bool = False
    """With ``refine_poses``: free each view's focal lengths and principal point too."""
    rolling_shutter: float | str = 0.0
    """MVSNet layout, video frames in view-id order: the sensor's top-to-bottom readout in frame steps;
    > 0 writes the frames unsheared to their given (middle-row) poses (:mod:`.rolling_shutter`);
    "auto" estimates it from the frames' matches and poses first (the estimate goes to the manifest)."""


# ----------------------------------------------------------------------------------------- helpers
def fingerprint(files: list[Path], root: Path) -> str:
    """Content hash of the input files (relative names, sizes, bytes): the input part of a cache key."""
    h = hashlib.sha1()
    for p in sorted(files):
        h.update(str(p.relative_to(root)).encode())
        h.update(str(p.stat().st_size).encode())
        with open(p, "rb") as f:
            while chunk := f.read(1 << 22):
                h.update(chunk)
    return h.hexdigest()[:16]


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) of an image file (reads the image; raises GomvsError on a bad file)."""
    img = read_image(path)
    return img.shape[1], img.shape[0]


def copy_image(src: Path, dst_stem: Path, link: bool = False) -> Path:
    """jpg/png are copied byte for byte (hard-linked with ``link``: files we made and never modify);
    other formats are re-encoded as png."""
    ext = src.suffix.lower()
    if ext in (".jpg", ".jpeg", ".png"):
        dst = dst_stem.with_suffix(".png" if ext == ".png" else ".jpg")
        try:
            if not link:
                raise OSError
            os.link(src, dst)
        except OSError:
            shutil.copyfile(src, dst)
    else:
        import cv2

        dst = dst_stem.with_suffix(".png")
        cv2.imwrite(str(dst), cv2.cvtColor(read_image(src), cv2.COLOR_RGB2BGR))
    return dst


def depth_line(dmin: float, dmax: float) -> dict:
    return {"depth_min": float(dmin), "depth_interval": float(dmax - dmin) / DEPTH_NUM, "depth_num": DEPTH_NUM,
            "depth_max": float(dmax)}


# ----------------------------------------------------------------------------------------- model -> workspace
def pinhole_like(cam) -> bool:
    """PINHOLE, or a perspective model whose distortion is all zero (COLMAP's undistorter keeps those)."""
    return cam.model_name in ("SIMPLE_PINHOLE", "PINHOLE") or (cam.is_undistorted() and not cam.is_perspective_fisheye())


def write_model_scene(run, rec, image_dir: Path, sel: SelectionConf, link: bool = False) -> dict:
    """Write images/, cams/, pair.txt and sfm/names.json for a PINHOLE pycolmap Reconstruction.

    Views are numbered 0..N-1 in image-name order. Returns manifest info.
    """
    for cam in rec.cameras.values():
        if not pinhole_like(cam):
            raise GomvsError(f"camera {cam.camera_id} is {cam.model_name} with distortion after undistortion; "
                             "this camera model is not supported, convert the model to PINHOLE")
    a = reconstruction_arrays(rec)
    # COLMAP puts pixel centres at +0.5 (the image corner is 0,0); the workspace convention puts
    # them at integers (K^-1 [x, y, 1] for pixel x, y), so the principal point moves by half a pixel.
    a["Ks"][:, 0, 2] -= 0.5
    a["Ks"][:, 1, 2] -= 0.5
    n = len(a["names"])
    ranges = depth_ranges(a["Ks"], a["extrinsics"], a["sizes"], a["points"], sel)
    missing = np.isnan(ranges[:, 0])
    if missing.all():
        raise GomvsError("the sparse model has no 3D points inside any view; cannot set depth ranges "
                         "(re-run SfM, or export the model with its points3D)")
    if missing.any():
        log.warn(f"{int(missing.sum())} view(s) see no sparse point; they get the widest range of the others")
        ranges[missing] = (np.nanmin(ranges[:, 0]), np.nanmax(ranges[:, 1]))
    scores = pair_scores(a["centers"], a["points"], a["point_index"], a["view_index"], sel)
    pairs = select_pairs(scores, list(range(n)), sel.num_src)
    lonely = [v for v, s in pairs.items() if not s]
    if lonely:
        log.warn(f"{len(lonely)} view(s) share no sparse point with any other view (e.g. view {lonely[0]}); "
                 "the depth stage has no source view for them")
    names = {}
    for v in log.track(range(n), "writing views"):
        src = image_dir / a["names"][v]
        dst = copy_image(src, run.out("images", view_name(v)), link)
        K = a["Ks"][v].copy()
        w, h = image_size(dst)
        if (w, h) != tuple(a["sizes"][v]):  # keep K at the resolution of the image beside it
            K[0] *= w / a["sizes"][v][0]
            K[1] *= h / a["sizes"][v][1]
        write_cam(run.out("cams", f"{view_name(v)}_cam.txt"),
                  Camera(a["extrinsics"][v], K, **depth_line(*ranges[v])))
        names[view_name(v)] = a["names"][v]
    write_pair(run.out("pair.txt"), pairs)
    run.out("sfm", "names.json").write_text(json.dumps(names, indent=1) + "\n")
    return {"views": n, "points": int(len(a["points"])),
            "mean_sources": float(np.mean([len(s) for s in pairs.values()])),
            "depth_range_median": [float(np.median(ranges[:, 0])), float(np.median(ranges[:, 1]))]}


# ----------------------------------------------------------------------------------------- MVSNet layout
def _snap_ratio(r: float) -> float:
    """A resolution ratio snapped to the nearest simple fraction (1600 -> 640 is 2/5)."""
    return float(Fraction(r).limit_denominator(8))


def _k_scale(K: np.ndarray, w: int, h: int) -> float:
    """Factor that brings K to a w x h image: 1 when its principal point fits the image, else the ratio
    of the image to the resolution K was made for (principal point near the centre of that one)."""
    if not (K[0, 2] > 1e-3 * w and K[1, 2] > 1e-3 * h):
        return 1.0  # a principal point at (or left of) the corner says nothing about a resolution
    sx, sy = w / (2 * K[0, 2]), h / (2 * K[1, 2])
    s = np.sqrt(sx * sy)
    if abs(np.log(s)) < np.log(1.3) or abs(sx - sy) > 0.15 * s:
        return 1.0
    return _snap_ratio(s)


def find_mvsnet(scene: Path, owned=lambda p: False) -> dict | None:
    """images/ (or blended_images/) + cams/ (+ pair.txt) in ``scene``; ``owned(path)`` leaves out a
    workspace's own outputs when the scene folder is (or holds) the workspace."""
    img = next((scene / d for d in ("images", "blended_images") if (scene / d).is_dir() and not owned(scene / d)),
               None)
    cams = scene / "cams"
    if img is None or not cams.is_dir() or owned(cams):
        return None
    pair = next((p for p in (scene / "pair.txt", cams / "pair.txt") if p.exists()), None)
    return {"images": img, "cams": cams, "pair": pair}


def _mvsnet_views(layout: dict) -> tuple[dict[int, Path], dict[int, Path]]:
    cams = {i: p for p in layout["cams"].glob("*_cam.txt") if (i := numeric_id(p.name)) is not None}
    imgs = {}
    for p in sorted(layout["images"].iterdir()):
        if p.suffix.lower() in IMAGE_EXTS and "mask" not in p.stem.lower() and (i := numeric_id(p.name)) is not None:
            imgs.setdefault(i, p)
    if not cams:
        raise GomvsError(f"{layout['cams']}: no cam files (XXXXXXXX_cam.txt); not an MVSNet-layout scene")
    lost = sorted(set(cams) - set(imgs))
    if lost:
        raise GomvsError(f"{layout['images']}: no image for view {lost[0]} (cams/{view_name(lost[0])}_cam.txt has one); "
                         "every cam file needs an image with the same number")
    return cams, imgs


def import_mvsnet(ws, layout: dict, conf: ImportConf, force: bool) -> tuple[StageResult, tuple | None]:
    cams_p, imgs_p = _mvsnet_views(layout)
    ids = sorted(cams_p)
    cams = {i: read_cam(cams_p[i]) for i in ids}  # malformed files raise one line here
    found = import_depth.find_mvsnet_maps(layout["cams"].parent, ids) if conf.depth else None
    plan, map_ranges = None, {}
    if found is not None:  # every map checked before anything is written
        missing, map_ranges = import_depth.check_all(found, ids, lambda v: image_size(imgs_p[v]), conf.allow_missing)
        plan = found, missing
    derived, empty = [], []
    for i, c in cams.items():
        if not (c.depth_range()[1] > c.depth_range()[0] > 0):
            # The release's test output writes '0 0 0 0' here: its depth maps give the range.
            rng = map_ranges.get(i)
            if rng is None and not found:
                raise GomvsError(f"{cams_p[i]}: the depth line gives no valid range ({c.depth_min} "
                                 f"{c.depth_interval}); expected 'depth_min depth_interval [depth_num depth_max]' "
                                 "with depth_min > 0")
            if rng is None:
                empty.append(i)
                continue
            cams[i] = Camera(c.extrinsic, c.K, **depth_line(*rng))
            derived.append(i)
    if derived:  # expected for the release's output, so not a warning
        log.logger.info(f"{len(derived)} cam file(s) have no depth range (e.g. {cams_p[derived[0]].name}); "
                        "taken from their depth maps")
    if empty:  # no range and no (usable) map: the widest range of the others, as for unseen COLMAP views
        ok = [cams[i].depth_range() for i in ids if i not in empty]
        if not ok:
            raise GomvsError(f"{layout['cams']}: no cam file has a depth range and no depth map gives one")
        wide = (min(r[0] for r in ok), max(r[1] for r in ok))
        for i in empty:
            cams[i] = Camera(cams[i].extrinsic, cams[i].K, **depth_line(*wide))
    pairs = None
    if layout["pair"] is not None and not conf.recompute_pairs:
        pairs = read_pair(layout["pair"])
        for ref, srcs in pairs.items():
            bad = [v for v in [ref] + [s for s, _ in srcs] if v not in cams]
            if bad:
                raise GomvsError(f"{layout['pair']}: view {bad[0]} has no cam file in {layout['cams']}; "
                                 "the pair file does not belong to this scene")
    files = [cams_p[i] for i in ids] + [imgs_p[i] for i in ids] + ([layout["pair"]] if layout["pair"] else [])
    if derived:
        files += [found.depth[i] for i in derived]
    options = {"source": "import", "layout": "mvsnet", **_key_options(conf),
               "inputs": fingerprint(files, layout["cams"].parent)}
    inputs = [layout["images"], layout["cams"], *([layout["pair"]] if layout["pair"] else [])]
    readout = conf.rolling_shutter
    turn = rolling_shutter.angular_velocities([cams[i].extrinsic for i in ids], str(layout["cams"])) \
        if readout else None  # checked before anything is written
    run = ws.begin("sfm", options, {}, force, layout=ws.plan_layout(inputs), protect=inputs)
    if run is None:
        return ws.hit("sfm"), plan
    estimate = None
    if readout == "auto":
        def frame(n):  # gray frame and K at its size
            img = read_image(imgs_p[ids[n]])
            return img.mean(axis=2).astype(np.uint8), cams[ids[n]].scaled(_k_scale(cams[ids[n]].K, *img.shape[1::-1])).K

        with log.status("estimating the rolling-shutter readout"):
            estimate = rolling_shutter.estimate_readout(frame, [cams[i].extrinsic for i in ids], str(layout["cams"]))
        readout = estimate["readout"]
    sizes, scaled, shift = {}, 0, 0.0
    for n, i in enumerate(log.track(ids, "importing views")):
        if readout:  # a new, lossless frame in the workspace; the given one is only read
            img = read_image(imgs_p[i])
            h, w = img.shape[:2]
        else:
            dst = copy_image(imgs_p[i], run.out("images", view_name(i)))
            w, h = image_size(dst)
        sizes[i] = w, h
        s = _k_scale(cams[i].K, w, h)
        cam = cams[i].scaled(s) if s != 1.0 else cams[i]
        scaled += s != 1.0
        if readout:
            write_image(run.out("images", view_name(i) + ".png"),
                        rolling_shutter.unshear(img, cam.K, turn[n], readout))
            shift = max(shift, rolling_shutter.largest_shift(cam.K, turn[n], readout))
        # The cam's numbers as written (write_cam round-trips float64): the depth stage builds the
        # hypothesis list from line 11 as the release's loader does, so rewriting it would move it.
        write_cam(run.out("cams", f"{view_name(i)}_cam.txt"), cam)
        cams[i] = cam
    if scaled:
        log.warn(f"{scaled} cam file(s) had K at another resolution than their image; rescaled to the image")

    def frusta_pairs():
        Ks = np.array([cams[i].K for i in ids])
        Es = np.array([cams[i].extrinsic for i in ids])
        wh = np.array([sizes[i] for i in ids])
        rng = np.array([cams[i].depth_range() for i in ids])
        pts, pidx, vidx = frustum_points(Ks, Es, wh, rng)
        centers = np.array([cams[i].center for i in ids])
        return select_pairs(pair_scores(centers, pts, pidx, vidx, conf.selection), ids, conf.selection.num_src)

    refined = None
    if conf.refine_poses:  # the refined cams replace the given ones, which go to sfm/given_cams/
        near = {v: [s for s, _ in ss] for v, ss in (pairs or frusta_pairs()).items()}
        cams, refined = pose_refine.refine_cams(run, ids, cams, run.out("images", "x").parent, near,
                                                conf.refine_intrinsics, conf.num_threads)
        for i in ids:
            write_cam(run.out("cams", f"{view_name(i)}_cam.txt"), cams[i])
        if refined and refined.get("applied") and plan is not None and plan[0]:
            # Review 8: maps made through the given poses, fused through moved ones, disagree by the move.
            log.warn(f"{len(plan[0])} imported depth map(s) were made through the given poses, which --refine-poses "
                     "moved (see the manifest's refine_poses); fuse them as they are, run `gomvs depth` for maps "
                     "through the refined poses, or import without --refine-poses")
    if pairs is None:
        pairs = frusta_pairs()
    write_pair(run.out("pair.txt"), pairs)
    run.out("sfm", "names.json").write_text(json.dumps({view_name(i): imgs_p[i].name for i in ids}, indent=1) + "\n")
    return run.commit({"views": len(ids), "rescaled_K": scaled, "pairs_from": "file" if layout["pair"] and not
                       conf.recompute_pairs else "frusta", "depth_lines_from_maps": derived,
                       **({"refine_poses": refined} if refined else {}),
                       **({"rolling_shutter": {"readout": readout, "largest_shift_px": round(shift, 2),
                                               **({"estimated": estimate} if estimate else {})}}
                          if conf.rolling_shutter else {})}), plan


# ----------------------------------------------------------------------------------------- COLMAP model
def _is_model(d: Path) -> bool:
    return all(any((d / f"{n}{e}").exists() for e in (".txt", ".bin")) for n in MODEL_FILES)


def find_model(scene: Path, owned=lambda p: False) -> Path | None:
    """The COLMAP model folder in ``scene`` (itself or below, 3 levels); undistorted ones first;
    ``owned(path)`` leaves out a workspace's own outputs (its sfm/ holds models too)."""
    found = [scene] if _is_model(scene) else []
    for depth in ("*", "*/*", "*/*/*"):
        found += [d for d in sorted(scene.glob(depth)) if d.is_dir() and _is_model(d) and not owned(d)]
    if not found:
        return None
    return min(found, key=lambda d: ("undistort" not in str(d.relative_to(scene)).lower(), len(d.parts)))


def find_image_root(scene: Path, model: Path, names: list[str]) -> Path | None:
    for root in (scene / "images", scene, model / "images", model.parent / "images", model.parent,
                 model.parent.parent / "images"):
        if names and all((root / n).is_file() for n in names):
            return root
    return None


def import_colmap(ws, scene: Path, model: Path, conf: ImportConf, force: bool, verbose: bool = False
                  ) -> tuple[StageResult, tuple | None]:
    import pycolmap

    try:
        rec = pycolmap.Reconstruction(str(model))
    except Exception as e:
        raise GomvsError(f"{model}: not a readable COLMAP model ({str(e).strip().splitlines()[-1][:120]})") from None
    names = sorted(rec.image(i).name for i in rec.reg_image_ids())
    if len(names) < 2:
        raise GomvsError(f"{model}: the model has {len(names)} registered image(s); need at least 2")
    root = find_image_root(scene, model, names)
    if root is None:
        raise GomvsError(f"{scene}: cannot find the model's images (e.g. '{names[0]}') under {scene}/images or "
                         f"beside {model}; put them in SCENE/images/")
    for n in names:
        read_image(root / n)  # unreadable or truncated images fail here, before anything is written
    files = [model / f for f in (f"{n}{e}" for n in MODEL_FILES for e in (".txt", ".bin")) if (model / f).exists()]
    options = {"source": "import", "layout": "colmap", **_key_options(conf),
               "inputs": fingerprint(files + [root / n for n in names], scene)}
    models = {c.model_name for c in rec.cameras.values()}
    undistort = not all(pinhole_like(c) for c in rec.cameras.values()) or conf.max_size > 0
    stereo = import_depth.colmap_stereo_dir(scene, model) if conf.depth else None
    plan = None
    if stereo is not None:
        if not all(pinhole_like(c) for c in rec.cameras.values()):
            raise GomvsError(f"{stereo}: COLMAP depth maps belong to undistorted images, but the model {model} is "
                             f"{', '.join(sorted(models))} (distorted); import the dense workspace's own sparse/ model")
        found = import_depth.find_colmap_maps(stereo, names)
        by_name = {rec.image(i).name: rec.cameras[rec.image(i).camera_id] for i in rec.reg_image_ids()}
        # Checked against the model's image sizes, before anything is written.
        missing, _ = import_depth.check_all(found, list(range(len(names))),
                                            lambda v: (by_name[names[v]].width, by_name[names[v]].height),
                                            conf.allow_missing)
        plan = found, missing
    run = ws.begin("sfm", options, {}, force, layout=ws.plan_layout([model, root]), protect=[model, root])
    if run is None:
        return ws.hit("sfm"), plan
    image_dir = root
    if undistort:
        from .colmap_worker import run_isolated

        out = run.out("sfm", "undistorted")
        with log.status(f"undistorting {len(names)} images ({', '.join(sorted(models))} -> PINHOLE)"):
            run_isolated("undistort_job", run.out("sfm", "colmap.log"), verbose, model=str(model),
                         image_dir=str(root), output=str(out), max_image_size=conf.max_size,
                         num_threads=conf.num_threads)
        rec = pycolmap.Reconstruction(str(out / "sparse"))
        image_dir = out / "images"
    info = write_model_scene(run, rec, image_dir, conf.selection)
    sparse = run.out("sfm", "sparse", "x").parent
    rec.write(str(sparse))
    if undistort:
        shutil.rmtree(run.out("sfm", "undistorted"))
    return run.commit({**info, "undistorted": undistort}), plan


def _key_options(conf: ImportConf) -> dict:
    d = asdict(conf)
    for k in ("num_threads", "scene", "depth", "allow_missing"):
        d.pop(k)
    for k in ("refine_poses", "refine_intrinsics", "rolling_shutter"):  # off: the key from before the option
        if not d[k]:
            d.pop(k)
    return d


# ----------------------------------------------------------------------------------------- entry point
@exclusive
def run(ws, conf: ImportConf, force: bool = False) -> StageResult:
    """Import ``conf.scene`` into workspace ``ws`` (as the sfm stage): ran (and the manifest) or cached."""
    if conf.refine_intrinsics and not conf.refine_poses:
        raise GomvsError("--refine-intrinsics goes with --refine-poses (it frees the cameras in the pose refinement)")
    if conf.scene is None:
        raise GomvsError("no scene folder given")
    rolling_shutter.check_readout(conf.rolling_shutter)
    scene = Path(conf.scene).expanduser()
    verbose = log.verbose()
    if not scene.exists():
        raise GomvsError(f"{scene}: scene folder not found")
    if not scene.is_dir():
        raise GomvsError(f"{scene}: not a folder; give the scene folder (with images/ and cams/, or a COLMAP model)")
    timer = log.Timer()
    layout = find_mvsnet(scene, ws.is_owned)
    model = None if layout else find_model(scene, ws.is_owned)
    if conf.rolling_shutter and not layout and model is not None:
        raise GomvsError(f"{model}: --rolling-shutter unshears video frames with given poses (an MVSNet-layout scene "
                         "with cams/, view ids in frame order); a COLMAP model's images have no frame order")
    if conf.refine_poses and not layout and model is not None:
        raise GomvsError(f"{model}: --refine-poses refines given cameras (an MVSNet-layout scene with cams/); a COLMAP "
                         "model is already bundle-adjusted with its points: import it without --refine-poses")
    if layout:
        result, plan = import_mvsnet(ws, layout, conf, force)
    elif model is not None:
        result, plan = import_colmap(ws, scene, model, conf, force, verbose)
    else:
        stereo = import_depth.colmap_stereo_dir(scene, None)
        if stereo is not None:
            raise GomvsError(f"{stereo}: COLMAP depth maps without their model: no sparse model (cameras, images, "
                             f"points3D .txt/.bin) in {scene}; import the dense workspace folder that holds "
                             "sparse/, images/ and stereo/")
        raise GomvsError(f"{scene}: neither an MVSNet-layout scene (images/ + cams/ + pair.txt) nor a COLMAP model "
                         "(cameras, images, points3D .txt/.bin); see `gomvs import --help`")
    what = "cache hit, nothing to do" if not result.ran else f"{result.manifest['views']} views"
    if result.ran and (rs := result.manifest.get("rolling_shutter")):
        how = "estimated from the frames; " if "estimated" in rs else ""
        what += (f", unsheared to their given poses for a rolling-shutter readout of {rs['readout']:g} frame steps "
                 f"({how}rows moved by up to {rs['largest_shift_px']:.1f} px)" if rs["readout"] else
                 f", copied as they are (the rolling-shutter readout{' estimated from the frames' if how else ''} "
                 "is 0: a global shutter)")
    if plan is not None:
        found, missing = plan
        depth = import_depth.run(ws, found, missing, force)
        what += f"; depth maps of {len(found.depth)} views ({found.layout}" + \
            (f" {found.kind}" if found.kind else "") + (", cached)" if not depth.ran else ")")
    log.summary("import", what, timer.elapsed, str(ws.root))
    return result
