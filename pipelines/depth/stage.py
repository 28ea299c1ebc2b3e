"""The depth stage: per-view depth and confidence maps (shared/DESIGN.md; issue #3).

``run(ws, conf, force=False)`` reads images, cams, pair.txt and normals from the workspace, prepares
one *sample* per reference view and hands it to a method backend (``conf.method``):

- ``"gomvs"``: the GoMVS network (pipelines/depth/gomvs_net; needs ``conf.weights``);
- ``"classic"``: the training-free method (pipelines/depth/classic, imported lazily) in two passes:
  a photometric plane sweep of every view, then each view refined against its sources' pass-1
  depths with a geometric-consistency confidence (pass-1 maps live in staging, so they resume too);
  optionally a third (``recount``): each view's confidence recounted against its neighbours' final
  maps (then pass-2 maps live in staging too);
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

from dataclasses import replace

from .. import log, parallel
from ..errors import GomvsError
from ..io import find_normal_file, view_name
from ..lazy import lazy_import
from ..workspace import StageResult, Workspace, exclusive
from .job import (  # noqa: F401  (re-exported: the stage's one namespace for tests and tools)
    DepthJob,
    _files,
    _pass1_file,
    _pass2_files,
    check_complete,
    job_device,
    make_backend,
    pass1_todo,
    pass2_todo,
    read_pass1,
    recount_plans,
    wants_gpu,
    write_result,
)
from .options import (  # noqa: F401  (re-exported)
    GOMVS_FUSION_CONF,
    METHODS,
    PRECISIONS,
    DepthConf,
    file_digest,
    fusion_conf_thresh,
    options_of,
    resolve_method,
    validate,
    views_per_sample,
)
from .views import (  # noqa: F401  (re-exported)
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
torch = lazy_import("torch")


def resolve_device(spec: str) -> torch.device:
    if spec == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if spec.startswith("cuda") and not torch.cuda.is_available():
        raise GomvsError(f"--device {spec}: CUDA is not available on this machine; use --device cpu")
    try:
        return torch.device(spec)
    except RuntimeError:
        raise GomvsError(f"--device '{spec}': expected auto, cpu, cuda or cuda:N") from None


@exclusive
def run(ws: Workspace, conf: DepthConf, force: bool = False) -> StageResult:
    """Run the depth stage: ran (and the manifest) or cached."""
    timer = log.Timer()
    validate(conf)
    ws.require_scene()
    sfm_key = ws.require_key("sfm", f"run `gomvs sfm IMAGES -w {ws.root}` or `gomvs import SCENE -w {ws.root}` first")
    method = resolve_method(conf)
    conf = replace(conf, num_views=views_per_sample(conf, method))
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
    infos2: list[dict] = []  # pass 2 of a three-pass one ("workers" holds the last pass)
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
        ran_as = conf.precision
        if method == "gomvs":
            from .gomvs_net.backend import effective_precision  # what runs: bf16 is float32 on some CPUs

            ran_as = effective_precision(conf.precision, device)
        label = f"depth ({method}, {device.type}, {ran_as}, {plan.describe()})"
        gpu = wants_gpu(conf, plan, device)
        predict = job.backend(device if plan.backend != "ray" else torch.device("cpu"))
        if getattr(predict, "refine", None):
            # Two passes (docs/depth_backends.md): pass 1 on every view a pending view needs, into staging.
            all_plans = plans if conf.views is None else plan_views(ws, replace(conf, views=None))[0]
            third = None
            if getattr(predict, "recount", None):
                # A third: pass 2 (into staging) on the pending views and the neighbours whose maps vote.
                third = recount_plans(ws, todo, all_plans, predict.conf.recount_views)
                second = pass2_todo(stage.dir, third, all_plans)
            first = pass1_todo(stage.dir, todo if third is None else second, all_plans)
            n = 2 if third is None else 3
            runs = parallel.map_unordered(replace(job, phase="pass1"), [[p] for p in first], conf.parallel,
                                          stage.dir, gpu=gpu)
            for _, _, info in log.track(runs, f"{label}, pass 1/{n}", total=len(first)):
                infos1.append(info)
            check_complete(stage.dir, [p.view for p in first], lambda v: [_pass1_file(v)], "the pass-1 depth")
            job = replace(job, phase="pass2")
            if third is not None:
                runs = parallel.map_unordered(job, [[p] for p in second], conf.parallel, stage.dir, gpu=gpu)
                for _, _, info in log.track(runs, f"{label}, pass 2/3", total=len(second)):
                    infos2.append(info)
                check_complete(stage.dir, [p.view for p in second], _pass2_files, "the pass-2 maps")
                job, batches = replace(job, phase="pass3"), [[p] for p in third]
            label += f", pass {n}/{n}"
        runs = parallel.map_unordered(job, batches, conf.parallel, stage.dir, gpu=gpu)
        for _, _, info in log.track(runs, label, total=len(batches)):
            infos.append(info)
        check_complete(stage.dir, [p.view for p in todo])
    result = stage.commit({"skipped_views": lonely,
                             "views_without_normals": no_normal, "device": str(device), "method": method,
                             "method_options": conf.method_options,  # as typed (the key holds what they resolve to)
                             "fusion_conf_thresh": fusion_conf_thresh(conf, method),
                             "workers": parallel.summarize(infos),
                             **({"workers_pass1": parallel.summarize(infos1)} if infos1 else {}),
                             **({"workers_pass2": parallel.summarize(infos2)} if infos2 else {})})
    kept = f", {stage.kept} kept" if stage.kept else ""
    log.summary("depth", f"{len(todo)} views computed, {stage.resumed} resumed{kept} ({method})", timer.elapsed,
                str(ws.path("depth")))
    return result
