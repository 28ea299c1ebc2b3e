"""The depth stage: per-view depth and confidence maps (shared/DESIGN.md; issue #3).

``run(ws, conf, force=False)`` reads images, cams, pair.txt and normals from the workspace, prepares
one *sample* per reference view and hands it to a method backend (``conf.method``):

- ``"gomvs"``: the GoMVS network (pipelines/depth/gomvs_net; needs ``conf.weights``);
- ``"classic"``: the training-free method (pipelines/depth/classic, imported lazily) in two passes:
  a photometric plane sweep of every view, then each view refined against its sources' pass-1
  depths with a geometric-consistency confidence (pass-1 maps live in staging, so they resume too);
- ``"classic-sweep"``: the photometric sweep alone (the previous default, one pass);
- ``"auto"``: gomvs when weights are given, else classic.

A backend is ``make_backend(conf, device) -> predict`` with ``predict(sample) -> dict`` (and
optionally ``predict.predict_batch(list) -> list``); the sample/result contract is documented in
:func:`views.prepare_sample` and docs/depth_backends.md.

Resolution (official test loader): images are downscaled, keeping the aspect ratio, so that
W <= max_size[0] and H <= max_size[1]; then padded (replicate, bottom/right) to a multiple of 32 for
the network and cropped back, so maps are at the resized size and K is scaled by the resize only.

Writes ``depth/XXXXXXXX.pfm`` (+ ``.png``), ``confidence/XXXXXXXX.pfm`` (the product of the stage
confidences for gomvs, as the official test script saves; + ``.png``) and ``confidence/XXXXXXXX_S.pfm``
per stage. Per-view resume under the same key; views already written are kept after interruption.

Bad input is checked for every view before any work: a NaN or malformed cam (one line naming it),
an image whose size does not fit its K (principal point far outside the image), a missing image.
Views without usable sources are skipped with a warning (listed in the manifest); a missing normal
map falls back to normals of the coarser stage's depth (warned once).
"""

from __future__ import annotations

import hashlib
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from .. import log, parallel, preview
from ..errors import GomvsError
from ..io import (
    find_normal_file,
    pfm_is_complete,
    read_pfm,
    view_name,
    write_pfm,
)
from ..lazy import lazy_import
from ..workspace import StageResult, Workspace, exclusive
from .views import (  # noqa: F401  (re-exported: the stage's one namespace for tests and tools)
    BASE,
    LIST_LEN,
    ViewPlan,
    check_camera_fits,
    depth_values,
    image_size,
    network_size,
    plan_views,
    prepare_sample,
)

# Loaded when a view is computed, not for a cache hit (see pipelines/lazy.py).
cv2 = lazy_import("cv2")
torch = lazy_import("torch")

METHODS = ("auto", "gomvs", "classic", "classic-sweep")
PRECISIONS = ("fp32", "bf16", "fp16")


@dataclass
class DepthConf:
    """Options of the depth stage (every field is recorded in the manifest)."""

    method: str = "auto"
    """"gomvs" (network, needs weights), "classic" (training-free) or "auto" (gomvs iff weights)."""
    weights: str | None = None
    """GoMVS checkpoint ({"model": state_dict}, official names)."""
    views: list[int] | None = None
    """Reference views to compute (None = every view with a cam file)."""
    num_views: int = 5
    """Views per sample: the reference plus num_views-1 sources from pair.txt (official test: 5)."""
    max_size: tuple[int, int] = (1152, 864)
    """Largest (W, H) fed to the network; larger images are downscaled keeping their aspect."""
    precision: str = "fp32"
    """fp32 | bf16 (fast on CPUs with AMX/AVX512-BF16, and Ampere+ GPUs) | fp16 (CUDA only)."""
    device: str = "auto"
    """auto (CUDA when present) | cpu | cuda | cuda:N."""
    batch_size: int = 1
    """Reference views per forward pass (same-size views are stacked)."""
    ndepths: tuple[int, int, int] = (48, 32, 8)
    """Hypotheses per stage (official 48/32/8)."""
    interval_ratios: tuple[float, float, float] = (4.0, 1.0, 0.5)
    """Hypothesis spacing per stage in initial intervals (DTU 4/1/0.5; BlendedMVS/TNT weights 4/1/0.25)."""
    interval_scale: float = 1.0
    """Multiplies the cam file's depth interval (the official DTU test script uses 1.06)."""
    inverse_depth: bool = False
    """Hypotheses uniform in inverse depth (GCP index computed in 1/d); for unbounded scenes."""
    max_elems: int = 64 * 1024 * 1024
    """Memory budget per chunk of the GCP gather / warping, in tensor elements (0 = unbounded)."""
    method_options: dict = field(default_factory=dict)
    """Free-form options of the chosen backend (e.g. the classic method's knobs)."""
    parallel: parallel.ParallelConf = field(default_factory=parallel.ParallelConf)
    """Where the views are computed: in this process, local workers or a Ray cluster (not in the key)."""


# ------------------------------------------------------------------------------------ helpers
def resolve_method(conf: DepthConf) -> str:
    if conf.method not in METHODS:
        raise GomvsError(f"unknown depth method '{conf.method}'; choose one of {', '.join(METHODS)}")
    if conf.method == "auto":
        return "gomvs" if conf.weights else "classic"
    return conf.method


# The release thresholds the product of the three stage probabilities at 0.03 (gomvs.md 3.4).
GOMVS_FUSION_CONF = 0.03


def fusion_conf_thresh(conf: DepthConf, method: str) -> float:
    """The confidence threshold fusion should default to for this method's maps (in the manifest)."""
    if method in ("classic", "classic-sweep"):
        from .classic.options import conf_for

        return conf_for(replace(conf, method=method)).fusion_thresh
    return GOMVS_FUSION_CONF


def resolve_device(spec: str) -> torch.device:
    if spec == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if spec.startswith("cuda") and not torch.cuda.is_available():
        raise GomvsError(f"--device {spec}: CUDA is not available on this machine; use --device cpu")
    try:
        return torch.device(spec)
    except RuntimeError:
        raise GomvsError(f"--device '{spec}': expected auto, cpu, cuda or cuda:N") from None


def make_backend(conf: DepthConf, method: str, device: torch.device):
    """The predict callable of the chosen method."""
    if method == "gomvs":
        from .gomvs_net.backend import make_backend as make
    else:
        from .classic.mvs import make_backend as make
    return make(replace(conf, method=method), device)


def file_digest(path: str | None) -> str | None:
    """sha256 (16 hex) of a checkpoint, so a changed file at the same path reruns the stage."""
    if not path:
        return None
    p = Path(path)
    if not p.is_file():
        raise GomvsError(f"{p}: checkpoint not found; give --weights a .ckpt/.pth file")
    h = hashlib.sha256()
    with open(p, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()[:16]


def _files(v: int) -> list[str]:
    return [f"depth/{view_name(v)}.pfm", f"confidence/{view_name(v)}.pfm"]


def _pass1_file(v: int) -> str:
    """Pass-1 depth of a two-pass method, kept in staging (not an output; gone at commit)."""
    return f"pass1/{view_name(v)}.pfm"


def read_pass1(staging: Path, v: int, hw: tuple[int, int], padded: tuple[int, int], device) -> torch.Tensor | None:
    """A view's pass-1 depth resized (nearest) to the sample's real size and zero-padded: [H,W] or None."""
    p = Path(staging) / _pass1_file(v)
    if not pfm_is_complete(p):
        return None
    d = read_pfm(p)
    h, w = hw
    if d.shape != (h, w):
        d = cv2.resize(d, (w, h), interpolation=cv2.INTER_NEAREST)
    out = np.zeros(padded, np.float32)
    out[:h, :w] = d
    return torch.from_numpy(out).to(device)


def pass1_todo(staging: Path, todo: list[ViewPlan], plans: list[ViewPlan]) -> list[ViewPlan]:
    """The views pass 1 still has to compute: each pending view and its sources (also outside
    --views, when they have a plan), without a pass-1 map in staging yet. A source without a plan
    (no sources of its own) goes without: pass 2 then runs without its depth."""
    by_id = {p.view: p for p in plans}
    need = list(dict.fromkeys(v for p in todo for v in [p.view, *p.sources] if v in by_id))
    return [by_id[v] for v in need if not pfm_is_complete(Path(staging) / _pass1_file(v))]


def write_result(run, sample: dict, result: dict) -> None:
    """Crop back to the real pixels and write confidences, previews, then the depth PFM last."""
    h, w = sample["valid_hw"]
    name = view_name(sample["view_id"])

    def crop(t) -> np.ndarray:
        a = t.detach().float().cpu().numpy() if torch.is_tensor(t) else np.asarray(t, np.float32)
        return np.ascontiguousarray(a[:h, :w]).astype(np.float32)

    depth = np.nan_to_num(crop(result["depth"]), nan=0.0, posinf=0.0, neginf=0.0)
    depth[depth < 0] = 0.0
    conf = np.clip(np.nan_to_num(crop(result["confidence"])), 0.0, 1.0)
    for s, c in enumerate(result.get("confidence_stages") or [], start=1):
        c = np.clip(np.nan_to_num(crop(c)), 0.0, 1.0)
        write_pfm(run.out("confidence", f"{name}_{s}.pfm"), c)
        preview.confidence_png(run.out("confidence", f"{name}_{s}.png"), c)
    preview.confidence_png(run.out("confidence", f"{name}.png"), conf)
    preview.depth_png(run.out("depth", f"{name}.png"), depth)
    write_pfm(run.out("confidence", f"{name}.pfm"), conf)
    write_pfm(run.out("depth", f"{name}.pfm"), depth)


# ------------------------------------------------------------------------------------ the per-view job
@dataclass
class DepthJob:
    """One batch of reference views -> their files in staging, wherever it runs (parallel.py).

    Picklable: it carries paths and options; the backend (a loaded checkpoint) is built on first
    use in the process that runs it and kept there for the next batch.
    """

    root: str
    staging: str
    conf: DepthConf
    method: str
    device: str
    """cpu | cuda[:N] | auto (Ray: the task's node decides; a GPU task sees its GPU as cuda)."""
    threads: int | None = None
    """torch threads of this worker; the training-free method follows it unless its options fix one."""
    phase: str | None = None
    """Two-pass methods: "pass1" writes pass-1 depth into staging, "pass2" refines with it; None = one pass."""

    def __getstate__(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if not k.startswith("_")}

    def backend(self, device: torch.device):
        if getattr(self, "_predict", None) is None:
            conf = self.conf
            if self.method in ("classic", "classic-sweep") and self.threads and "threads" not in conf.method_options:
                conf = replace(conf, method_options={**conf.method_options, "threads": self.threads})
            self._predict = make_backend(conf, self.method, device)
        return self._predict

    def __call__(self, batch: list[ViewPlan]) -> list[int]:
        spec = self.device
        if spec == "auto":
            spec = "cuda" if torch.cuda.is_available() else "cpu"
        device = torch.device(spec)
        predict = self.backend(device)
        if getattr(self, "_ws", None) is None:  # one per worker: it caches the sfm manifest's layout
            self._ws = Workspace(self.root)
        ws, out = self._ws, parallel.StagingDir(self.staging)
        if self.phase is not None:
            for p in batch:
                self._two_pass(ws, out, predict, p, device)
            return [p.view for p in batch]
        batched = getattr(predict, "predict_batch", None) if len(batch) > 1 else None
        samples = [prepare_sample(ws, p, self.conf, device) for p in batch]
        results = batched(samples) if batched else [predict(s) for s in samples]
        for s, r in zip(samples, results):
            write_result(out, s, r)
        return [p.view for p in batch]


    def _two_pass(self, ws: Workspace, out, predict, p: ViewPlan, device: torch.device) -> None:
        s = prepare_sample(ws, p, self.conf, device)
        if self.phase == "pass1":
            h, w = s["valid_hw"]
            d = np.nan_to_num(predict(s)["depth"].detach().float().cpu().numpy()[:h, :w], nan=0.0, posinf=0.0,
                              neginf=0.0)
            write_pfm(out.out(_pass1_file(p.view)), np.ascontiguousarray(np.maximum(d, 0)).astype(np.float32))
            return
        padded = tuple(s["imgs"].shape[-2:])
        depth1 = read_pass1(self.staging, p.view, s["valid_hw"], padded, device)
        if depth1 is None:
            raise GomvsError(f"{self.staging}: pass-1 depth of view {view_name(p.view)} is missing; rerun")
        srcs = [read_pass1(self.staging, u, s["valid_hw"], padded, device) for u in p.sources]
        write_result(out, s, predict.refine(s, depth1, srcs))


def job_device(conf: DepthConf, plan: parallel.Plan, device: torch.device) -> str:
    """The device a job asks for: the driver's choice locally; on Ray "auto" is left to each node."""
    if plan.backend == "ray":
        return "auto" if conf.device == "auto" else device.type
    return str(device)


def wants_gpu(conf: DepthConf, plan: parallel.Plan, device: torch.device) -> bool | None:
    if plan.backend == "ray" and conf.device == "auto":
        return None  # a GPU per task when the cluster has GPUs
    return device.type == "cuda"


def check_complete(staging: Path, views: list[int]) -> None:
    """Every view's PFMs are whole where the driver reads them (a node's write on shared storage
    that did not arrive is recomputed by the rerun, never committed)."""
    bad = [v for v in views if not all(pfm_is_complete(Path(staging) / f) for f in _files(v))]
    for v in bad:
        for f in _files(v):
            (Path(staging) / f).unlink(missing_ok=True)
    if bad:
        raise GomvsError(f"{staging}: the depth of {len(bad)} view(s) (e.g. {view_name(bad[0])}) did not arrive "
                         "complete; is the workspace on storage every node shares? rerun to compute them")


# ------------------------------------------------------------------------------------ stage
def options_of(conf: DepthConf, method: str) -> dict:
    """The options that define the results (device, batch size and memory budget do not)."""
    opts = asdict(conf)
    for k in ("device", "batch_size", "max_elems", "parallel"):
        opts.pop(k)
    # Views are not part of the key: a view's maps do not depend on which others were asked for, so a
    # `--views` run is checked and merged view by view (Workspace.begin's per-view manifest).
    opts["views"] = None
    opts["method"] = method
    opts["weights_sha256"] = file_digest(conf.weights) if method == "gomvs" else None
    opts["weights"] = str(Path(conf.weights).name) if conf.weights else None
    if method in ("classic", "classic-sweep"):
        # The resolved options, defaults included: a new default in a later release must re-key the
        # maps an older one cached (method_options holds only what the user typed).
        from .classic.options import conf_for  # not .mvs: a cache hit must not load torch

        resolved = asdict(conf_for(replace(conf, method=method)))
        resolved.pop("threads")  # how many threads compute it, not what is computed
        opts["classic"] = resolved
    return opts


def validate(conf: DepthConf) -> None:
    if conf.method_options:
        method = resolve_method(conf)
        if method == "gomvs":
            raise GomvsError(f"--option {', '.join(conf.method_options)}: method options belong to the "
                             "training-free methods (classic, classic-sweep), not to the GoMVS network")
        from .classic.options import ClassicConf

        ClassicConf.checked(conf.method_options)  # names, types, the method's own rules: one line each
    if conf.precision not in PRECISIONS:
        raise GomvsError(f"--precision '{conf.precision}': choose fp32, bf16 or fp16")
    if conf.num_views < 2:
        raise GomvsError("--num-views must be at least 2 (the reference and one source)")
    if conf.batch_size < 1:
        raise GomvsError("--batch-size must be at least 1")
    if len(conf.ndepths) != 3 or len(conf.interval_ratios) != 3 or min(conf.ndepths) < 2:
        raise GomvsError("--ndepths / --interval-ratios need three values each (ndepths >= 2)")
    if min(conf.max_size) < BASE:
        raise GomvsError(f"--max-size must be at least {BASE}x{BASE}")
    parallel.validate(conf.parallel)


@exclusive
def run(ws: Workspace, conf: DepthConf, force: bool = False) -> StageResult:
    """Run the depth stage: ran (and the manifest) or cached."""
    timer = log.Timer()
    validate(conf)
    ws.require_scene()
    sfm_key = ws.require_key("sfm", f"run `gomvs sfm IMAGES -w {ws.root}` or `gomvs import SCENE -w {ws.root}` first")
    method = resolve_method(conf)
    # On Ray the GPUs are the cluster's: the driver need not have one. An explicit device (or fp16,
    # which needs CUDA) is checked before anything else; "auto" is resolved only when there is
    # work, so a cache hit never loads torch.
    remote_cuda = conf.parallel.ray is not None and conf.device.startswith("cuda")
    if remote_cuda:
        device = torch.device("cuda")
    elif conf.device != "auto" or conf.precision == "fp16":
        device = resolve_device(conf.device)
    else:
        device = None
    if conf.precision == "fp16" and device.type != "cuda":
        raise GomvsError(f"--precision fp16 needs a CUDA device (this run would use {device.type}); "
                         "use --precision bf16 (fast on recent CPUs) or fp32")
    plans, lonely = plan_views(ws, conf)
    if not plans:
        raise GomvsError(f"{ws.pair_path}: no view has source views; check pair.txt (rerun `gomvs sfm`)")
    opts = options_of(conf, method)
    stage = ws.begin("depth", opts, {"sfm": sfm_key, "normals": ws.key("normals")}, force,
                     views=[p.view for p in plans], partial=conf.views is not None)
    if stage is None:
        log.summary("depth", f"{len(plans)} views up to date (cache hit)", timer.elapsed, str(ws.path("depth")))
        return ws.hit("depth")
    todo_ids = set(stage.pending([p.view for p in plans], _files))
    todo = [p for p in plans if p.view in todo_ids]
    device = device or resolve_device(conf.device)
    if not remote_cuda:
        conf = replace(conf, parallel=parallel.for_device(conf.parallel, device.type))
    parallel.prestart(conf.parallel, -(-len(todo) // conf.batch_size), __name__)  # overlaps the driver's torch import
    infos: list[dict] = []
    infos1: list[dict] = []  # pass 1 of a two-pass method (its own workers)
    if todo:
        batches = [todo[i:i + conf.batch_size] for i in range(0, len(todo), conf.batch_size)]
        plan = parallel.resolve(conf.parallel, len(batches))
        job = DepthJob(str(ws.root), str(stage.dir), conf, method, job_device(conf, plan, device), plan.threads)
        # A bad checkpoint fails here, in the driver, before any worker starts (serial runs keep it).
        job.backend(device if plan.backend != "ray" else torch.device("cpu"))
    no_normal = [p.view for p in todo if find_normal_file(ws.path("normals"), p.view) is None]
    deferred = (ws.manifest("normals") or {}).get("options", {}).get("source") == "coarse"
    if no_normal:
        # Chosen by the normals stage (no monocular checkpoint): say so quietly; otherwise warn.
        say = log.logger.info if deferred else log.warn
        say(f"no normal map for {len(no_normal)} view(s) (e.g. {view_name(no_normal[0])}) in "
            f"{ws.path('normals')}; using normals from the coarser stage's depth"
            + ("" if deferred else " (run `gomvs normals` for monocular normals)"))
    if todo:
        label = f"depth ({method}, {device.type}, {conf.precision}, {plan.describe()})"
        gpu = wants_gpu(conf, plan, device)
        if getattr(job.backend(device if plan.backend != "ray" else torch.device("cpu")), "refine", None):
            # Two passes (docs/depth_backends.md): pass 1 on every view a pending view needs, into staging.
            all_plans = plans if conf.views is None else plan_views(ws, replace(conf, views=None))[0]
            first = pass1_todo(stage.dir, todo, all_plans)
            runs = parallel.map_unordered(replace(job, phase="pass1"), [[p] for p in first], conf.parallel,
                                          stage.dir, gpu=gpu)
            for _, _, info in log.track(runs, f"{label}, pass 1/2", total=len(first)):
                infos1.append(info)
            job = replace(job, phase="pass2")
            label += ", pass 2/2"
        runs = parallel.map_unordered(job, batches, conf.parallel, stage.dir, gpu=gpu)
        for _, _, info in log.track(runs, label, total=len(batches)):
            infos.append(info)
        check_complete(stage.dir, [p.view for p in todo])
    result = stage.commit({"skipped_views": lonely,
                             "views_without_normals": no_normal, "device": str(device), "method": method,
                             "fusion_conf_thresh": fusion_conf_thresh(conf, method),
                             "workers": parallel.summarize(infos),
                             **({"workers_pass1": parallel.summarize(infos1)} if infos1 else {})})
    kept = f", {stage.kept} kept" if stage.kept else ""
    log.summary("depth", f"{len(todo)} views computed, {stage.resumed} resumed{kept} ({method})", timer.elapsed,
                str(ws.path("depth")))
    return result
