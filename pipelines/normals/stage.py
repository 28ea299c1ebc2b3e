"""The normals stage (`gomvs normals`): per-view surface normals into ``WS/normals/``.

Sources (``NormalsConf.source``):
- ``mono``: a monocular model (``--model``, default omnidata, checkpoint from ``--weights``) run on
  overlapping tiles at any image size (tiling.py); output at the image's resolution.
- ``depth``: the closed form (from_depth.py) from depth maps already in the workspace
  (``depth_dir``, default ``depth/``, ``XXXXXXXX.pfm``); output at the depth map's resolution. Use it
  after a depth run (or on imported depth), knowing that `gomvs depth` then reruns with these normals.
- ``coarse``: write no maps and record that the depth stage derives its normals from its own
  coarser stage's depth (the training-free default of DESIGN.md). Nothing to compute, so it is
  instant; ``gomvs depth`` sees no normal file and uses the closed form on its coarse depth.
- ``files``: import normal maps made elsewhere (``normals_dir``): our ``XXXXXXXX.npy`` or the
  authors' released ``NNNNNN_normal.npy``, copied byte for byte (they load unchanged).
- ``auto`` (default): ``mono`` when weights are given, else ``coarse``. Not ``depth``: reading the
  workspace's depth by default would make normals and depth invalidate each other on every rerun.

Outputs: ``normals/XXXXXXXX.npy`` ([3,H,W] float32 (n+1)/2, unit n in the camera frame facing the
camera, zero vector = invalid, stored as 0.5) and ``normals/XXXXXXXX.png`` previews; per-view resume
under the same key; the manifest records the source and every option that shaped the maps.
"""

from __future__ import annotations

import hashlib
import shutil
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Literal

import numpy as np

from .. import io, log, parallel, preview
from ..errors import GomvsError
from ..lazy import lazy_import
from ..workspace import StageResult, Workspace, exclusive

# torch loads only when a view is computed, never for a cache hit (see pipelines/lazy.py).
torch = lazy_import("torch")
_tiling = lazy_import("pipelines.normals.tiling")
_from_depth = lazy_import("pipelines.normals.from_depth")


def predict_tiled(image, predict, conf):
    """:func:`pipelines.normals.tiling.predict_tiled` (a module attribute, so tests can wrap it)."""
    return _tiling.predict_tiled(image, predict, conf)

Source = Literal["auto", "mono", "depth", "coarse", "files"]


@dataclass
class NormalsConf:
    source: Source = "auto"
    """Where normals come from: mono | depth | coarse | files | auto (mono with weights, else coarse)."""
    model: str = "omnidata"
    """Monocular model name (registry in models.py)."""
    weights: Path | None = None
    """Local checkpoint for the monocular model (never downloaded)."""
    trust_checkpoint: bool = False
    """Allow full unpickling of a checkpoint that holds more than tensors (only for trusted files)."""
    tile_size: int = 384
    """Square tile = model input size, pixels of the working image."""
    overlap: int = 192
    """Minimum overlap between neighbouring tiles, pixels."""
    batch_size: int = 4
    """Tiles per forward pass."""
    scale: float = 1.0
    """Working resolution for tiling = image size x scale; output is at image size."""
    align_global: bool = True
    """Rotate the tile mosaic onto a whole-image prediction."""
    depth_dir: str = "depth"
    """For source=depth: folder in the workspace holding XXXXXXXX.pfm."""
    max_depth_jump: float | None = None
    """For source=depth: neighbours off the centre depth by more than this fraction are not fitted.
    Cleaner at occlusion edges but it also cuts grazing planes into collinear strips (bad fits
    there), so the default is None, the official behaviour (every neighbour with depth counts)."""
    normals_dir: Path | None = None
    """For source=files: folder with XXXXXXXX.npy or NNNNNN_normal.npy maps."""
    views: list[int] | None = None
    """View ids to process (None = all)."""
    device: str = "auto"
    """torch device for the model: auto | cpu | cuda[:N]."""
    precision: Literal["fp32", "bf16", "fp16"] = "fp32"
    """Model arithmetic (bf16/fp16 where the device supports them)."""
    extra: dict = field(default_factory=dict)
    """Reserved for model-specific options (recorded in the key)."""
    parallel: parallel.ParallelConf = field(default_factory=parallel.ParallelConf)
    """Where the views are computed: in this process, local workers or a Ray cluster (not in the key)."""


def resolve_source(conf: NormalsConf) -> str:
    if conf.source == "auto":
        return "mono" if conf.weights is not None else "coarse"
    return conf.source


def read_view_normal(folder: Path, view: int) -> np.ndarray | None:
    """Unit normals [3,H,W] of one view from ``folder`` (our name or the authors' released name),
    exactly as stored (no flipping, no resizing); None when the view has no file."""
    path = io.find_normal_file(Path(folder), view)
    return None if path is None else io.read_normal(path)


def _files(view: int) -> list[str]:
    name = io.view_name(view)
    return [f"normals/{name}.npy", f"normals/{name}.png"]


def _device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(name)
    except RuntimeError:
        raise GomvsError(f"--device '{name}': not a torch device (auto, cpu, cuda, cuda:1)") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise GomvsError(f"--device {name}: CUDA is not available on this machine; use --device cpu")
    return dev


def _check(conf: NormalsConf) -> None:
    if conf.source not in ("auto", "mono", "depth", "coarse", "files"):
        raise GomvsError(f"--from '{conf.source}': choose mono, depth, coarse or files")
    if conf.tile_size < 32:
        raise GomvsError(f"--tile-size {conf.tile_size}: must be at least 32")
    if not 0 <= conf.overlap < conf.tile_size:
        raise GomvsError(f"--overlap {conf.overlap}: must be >= 0 and smaller than --tile-size {conf.tile_size}")
    if conf.batch_size < 1:
        raise GomvsError(f"--batch-size {conf.batch_size}: must be at least 1")
    if not conf.scale > 0:
        raise GomvsError(f"--scale {conf.scale}: must be positive")
    if conf.max_depth_jump is not None and not conf.max_depth_jump > 0:
        raise GomvsError(f"--max-depth-jump {conf.max_depth_jump}: must be positive")
    parallel.validate(conf.parallel)


def _folder_fingerprint(files: list[Path]) -> str:
    """Names, sizes and mtimes: a cheap identity for input maps that no stage manifest covers."""
    h = hashlib.sha256()
    for p in files:
        st = p.stat()
        h.update(f"{p.name}:{st.st_size}:{st.st_mtime_ns};".encode())
    return h.hexdigest()[:16]


def _image_size(ws: Workspace, view: int) -> tuple[int, int]:
    img = io.read_image(ws.image_path(view))
    return img.shape[0], img.shape[1]


def _oriented(normal: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Face the camera; keep zero (invalid) vectors zero."""
    return io.orient_to_camera(normal, K).astype(np.float32)


def _write(run, view: int, normal: np.ndarray) -> None:
    name = io.view_name(view)
    io.write_normal(run.out("normals", f"{name}.npy"), normal)
    preview.normal_png(run.out("normals", f"{name}.png"), normal)


# ----------------------------------------------------------------------------- per-source work


@dataclass
class NormalsJob:
    """One view's normal map into staging, wherever it runs (pipelines/parallel.py). The monocular
    model is loaded on first use in the process that runs the job and kept for its next views."""

    root: str
    staging: str
    conf: NormalsConf
    source: str  # "mono" | "depth"
    depth_files: dict[int, str]
    device: str  # cpu | cuda[:N] | auto (Ray: the task's node decides)

    def __getstate__(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if not k.startswith("_")}

    def model(self):
        if getattr(self, "_model", None) is None:
            from .models import load_model

            conf = self.conf
            device = _device("cuda" if self.device == "auto" and torch.cuda.is_available() else
                             "cpu" if self.device == "auto" else self.device)
            model = load_model(conf.model, conf.weights, device, conf.precision, conf.trust_checkpoint)
            if conf.tile_size % model.size_multiple:
                raise GomvsError(f"--tile-size {conf.tile_size}: the {model.name} model needs a multiple of "
                                 f"{model.size_multiple} (trained at {model.tile_size})")
            self._model = model
        return self._model

    def __call__(self, v: int) -> int:
        ws, out, conf = Workspace(self.root), parallel.StagingDir(self.staging), self.conf
        if self.source == "mono":
            model = self.model()
            tiling = _tiling.TilingConf(conf.tile_size, conf.overlap, conf.batch_size, conf.scale, conf.align_global)
            img = io.read_image(ws.image_path(v))
            x = torch.from_numpy(img).permute(2, 0, 1).float().div(255)
            n = predict_tiled(x, model.predict, tiling).cpu().numpy()
            _write(out, v, _oriented(n, ws.camera(v).K))
            return v
        path = Path(self.depth_files[v])
        depth = io.read_depth(path)  # one channel, finite, >= 0
        h_img, w_img = _image_size(ws, v)
        cam = ws.camera(v).scaled(depth.shape[1] / w_img, depth.shape[0] / h_img)
        n = _from_depth.normals_from_depth(torch.from_numpy(depth)[None], torch.from_numpy(cam.K).float()[None],
                                           max_depth_jump=conf.max_depth_jump)[0].numpy()
        _write(out, v, n)
        return v


def _fan_out(ws: Workspace, conf: NormalsConf, run, views: list[int], source: str,
             depth_files: dict[int, Path]) -> dict:
    """Every view through a NormalsJob on the configured back-end; per-worker figures for the manifest."""
    if conf.parallel.ray is None and source != "depth":
        conf = replace(conf, parallel=parallel.for_device(conf.parallel, _device(conf.device).type))
    plan = parallel.resolve(conf.parallel, len(views))
    on_ray_auto = plan.backend == "ray" and conf.device == "auto"
    if on_ray_auto:
        device, gpu = "auto", None
    elif plan.backend == "ray" and conf.device.startswith("cuda"):
        device, gpu = "cuda", True  # the cluster's GPUs, not the driver's
    else:
        dev = _device(conf.device)
        device, gpu = str(dev), dev.type == "cuda"
    if source == "depth":
        device, gpu = "cpu", False  # the closed form is cheap CPU work
    job = NormalsJob(str(ws.root), str(run.dir), conf, source, {v: str(p) for v, p in depth_files.items()}, device)
    infos = []
    runs = parallel.map_unordered(job, views, conf.parallel, run.dir, gpu=gpu)
    for _, _, info in log.track(runs, f"normals ({source}, {plan.describe()})", total=len(views)):
        infos.append(info)
    bad = [v for v in views if not _complete(run.dir, v)]
    if bad:
        for v in bad:
            for f in _files(v):
                (run.dir / f).unlink(missing_ok=True)
        raise GomvsError(f"{run.dir}: the normals of {len(bad)} view(s) (e.g. {io.view_name(bad[0])}) did not "
                         "arrive complete; is the workspace on storage every node shares? rerun to compute them")
    return {"workers": parallel.summarize(infos)}


def _complete(staging: Path, v: int) -> bool:
    """The view's .npy loads its header and has the bytes it announces (written by any node)."""
    path = staging / f"normals/{io.view_name(v)}.npy"
    try:
        arr = np.load(path, mmap_mode="r", allow_pickle=False)
        return arr.ndim == 3 and (staging / f"normals/{io.view_name(v)}.png").exists()
    except (OSError, ValueError):
        return False


def _run_mono(ws: Workspace, conf: NormalsConf, run, views: list[int]) -> dict:
    return {"model": conf.model, **_fan_out(ws, conf, run, views, "mono", {})}


def _depth_files(ws: Workspace, conf: NormalsConf, views: list[int]) -> dict[int, Path]:
    folder = ws.path(conf.depth_dir)
    found = {v: folder / f"{io.view_name(v)}.pfm" for v in views}
    return {v: p for v, p in found.items() if p.exists()}


def _run_depth(ws: Workspace, conf: NormalsConf, run, views: list[int], depth_files: dict[int, Path]) -> dict:
    missing = [v for v in views if v not in depth_files]
    if missing:
        log.warn(f"{len(missing)} views have no depth map in {ws.path(conf.depth_dir)} (e.g. view {missing[0]}); "
                 "they get no normal map")
    info = _fan_out(ws, conf, run, [v for v in views if v in depth_files], "depth", depth_files)
    return {"views_without_depth": missing, **info}


def _run_files(ws: Workspace, conf: NormalsConf, run, views: list[int]) -> dict:
    folder = Path(conf.normals_dir) if conf.normals_dir else None
    if folder is None or not folder.is_dir():
        raise GomvsError(f"--normals-dir {folder}: not a folder; give the folder with XXXXXXXX.npy or "
                         "NNNNNN_normal.npy maps")
    missing = []
    for v in log.track(views, "normals (import)"):
        src = io.find_normal_file(folder, v)
        if src is None:
            missing.append(v)
            continue
        n = io.read_normal(src)  # validates the file
        name = io.view_name(v)
        shutil.copyfile(src, run.out("normals", f"{name}.npy"))  # unchanged bytes
        preview.normal_png(run.out("normals", f"{name}.png"), n)
    if missing:
        log.warn(f"{len(missing)} views have no normal map in {folder} (e.g. view {missing[0]})")
    return {"views_without_file": missing}


# ----------------------------------------------------------------------------- the stage


@exclusive
def run(ws: Workspace, conf: NormalsConf, force: bool = False) -> StageResult:
    """Compute (or record the source of) normals for the workspace's views: ran (and the manifest) or cached."""
    timer = log.Timer()
    _check(conf)
    ws.require_scene()
    source = resolve_source(conf)
    all_views = ws.view_ids()
    views = all_views if conf.views is None else sorted(set(conf.views) & set(all_views))
    if conf.views is not None and len(views) != len(set(conf.views)):
        bad = sorted(set(conf.views) - set(all_views))
        raise GomvsError(f"--views: no camera for view(s) {bad[:5]} in {ws.cams_dir}")
    if source == "mono" and conf.weights is None:
        raise GomvsError(f"--from mono needs --weights CKPT for the {conf.model} model")

    # The key covers every view (a view's map does not depend on which others were asked for), so a
    # `--views` run is checked and merged view by view (Workspace.begin's per-view manifest).
    options: dict = {"source": source, "views": all_views}
    upstream: dict = {"sfm": ws.key("sfm")}
    produce = views  # the views that get a map
    depth_files: dict[int, Path] = {}
    if source == "mono":
        if not Path(conf.weights).is_file():
            raise GomvsError(f"{conf.weights}: checkpoint not found")
        from .models import MODELS, fingerprint  # cheap: the registry holds strings

        if conf.model not in MODELS:
            raise GomvsError(f"unknown normal model '{conf.model}'; choose one of: {', '.join(sorted(MODELS))}")

        options.update(model=conf.model, weights=fingerprint(Path(conf.weights)), tile_size=conf.tile_size,
                       overlap=conf.overlap, scale=conf.scale, align_global=conf.align_global,
                       precision=conf.precision, extra=conf.extra)
    elif source == "depth":
        depth_files = _depth_files(ws, conf, all_views)
        produce = [v for v in views if v in depth_files]
        if not depth_files:
            log.warn(f"no depth maps in {ws.path(conf.depth_dir)}: recording that normals come from the "
                     "coarse depth during `gomvs depth`")
            source = "coarse"
            options["source"] = source
        else:
            options.update(depth_dir=conf.depth_dir, max_depth_jump=conf.max_depth_jump)
            upstream["depth"] = (ws.key("depth") if conf.depth_dir == "depth"
                                 else _folder_fingerprint(sorted(depth_files.values())))
    elif source == "files":
        folder = Path(conf.normals_dir) if conf.normals_dir else None
        if folder is None or not folder.is_dir():
            raise GomvsError(f"--normals-dir {folder}: not a folder; give the folder with XXXXXXXX.npy or "
                             "NNNNNN_normal.npy maps")
        found = {v: p for v in all_views if (p := io.find_normal_file(folder, v)) is not None}
        files = sorted(found.values())
        produce = [v for v in views if v in found]
        options.update(normals_dir=str(folder.resolve()), files=_folder_fingerprint(files))

    per_view = source != "coarse"
    stage_run = ws.begin("normals", options, upstream, force, views=produce if per_view else None,
                         partial=per_view and conf.views is not None)
    if stage_run is None:
        log.summary("normals", f"cached ({source})", timer.elapsed, str(ws.path("normals")))
        return ws.hit("normals")
    todo = stage_run.pending(produce, _files) if per_view else []
    if source == "mono":
        info = _run_mono(ws, conf, stage_run, todo) if todo else {"model": conf.model}
    elif source == "depth":
        info = _run_depth(ws, conf, stage_run, todo, depth_files)
        info["views_without_depth"] = [v for v in views if v not in depth_files]
        if info["views_without_depth"] and not todo:
            log.warn(f"{len(info['views_without_depth'])} views have no depth map in {ws.path(conf.depth_dir)}; "
                     "they get no normal map")
    elif source == "files":
        info = _run_files(ws, conf, stage_run, todo)
        info["views_without_file"] = [v for v in views if v not in produce]
    else:
        info = {"note": "no maps written: gomvs depth derives normals from its coarse-stage depth"}
    written = len(stage_run.held_after()) if per_view else 0
    result = stage_run.commit({"source": source, "maps": written, **info})
    what = f"{written} normal maps ({source})" if source != "coarse" else "deferred to the coarse depth (coarse)"
    log.summary("normals", what, timer.elapsed, str(ws.path("normals")))
    return result
