"""The depth stage's per-view job: one batch of reference views -> their files in staging.

:class:`DepthJob` runs wherever :mod:`pipelines.parallel` sends it (this process, local workers, a
Ray node). Two-pass methods run it twice: ``phase="pass1"`` writes each view's pass-1 depth into
staging, ``phase="pass2"`` refines each view against its own and its sources' pass-1 maps. A third
pass (the classic method's ``recount``): pass 2 writes into staging too, and ``phase="pass3"``
recounts each view's confidence against its neighbours' pass-2 maps.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from .. import parallel, preview
from ..errors import GomvsError
from ..io import pfm_is_complete, read_pfm, view_name, write_pfm
from ..lazy import lazy_import
from ..workspace import Workspace
from .options import DepthConf
from .views import ViewPlan, prepare_sample

cv2 = lazy_import("cv2")
torch = lazy_import("torch")


def make_backend(conf: DepthConf, method: str, device: torch.device):
    """The predict callable of the chosen method."""
    if method == "gomvs":
        from .gomvs_net.backend import make_backend as make
    else:
        from .classic.mvs import make_backend as make
    return make(replace(conf, method=method), device)


def _files(v: int) -> list[str]:
    return [f"depth/{view_name(v)}.pfm", f"confidence/{view_name(v)}.pfm"]


def _pass1_file(v: int) -> str:
    """Pass-1 depth of a two-pass method, kept in staging (not an output; gone at commit)."""
    return f"pass1/{view_name(v)}.pfm"


def _pass2_files(v: int) -> list[str]:
    """Pass-2 depth and confidence of a three-pass method, kept in staging like pass 1's."""
    return [f"pass2/{view_name(v)}.pfm", f"pass2/{view_name(v)}_conf.pfm"]


def read_padded(path: Path, hw: tuple[int, int], padded: tuple[int, int], device) -> torch.Tensor | None:
    """A map resized (nearest) to the sample's real size and zero-padded: [H,W], or None when absent."""
    if not pfm_is_complete(path):
        return None
    d = read_pfm(path)
    h, w = hw
    if d.shape != (h, w):
        d = cv2.resize(d, (w, h), interpolation=cv2.INTER_NEAREST)
    out = np.zeros(padded, np.float32)
    out[:h, :w] = d
    return torch.from_numpy(out).to(device)


def read_pass1(staging: Path, v: int, hw: tuple[int, int], padded: tuple[int, int], device) -> torch.Tensor | None:
    """A view's pass-1 depth resized (nearest) to the sample's real size and zero-padded: [H,W] or None."""
    return read_padded(Path(staging) / _pass1_file(v), hw, padded, device)


def pass1_todo(staging: Path, todo: list[ViewPlan], plans: list[ViewPlan]) -> list[ViewPlan]:
    """The views pass 1 still has to compute: each pending view and its sources (also outside
    --views, when they have a plan), without a pass-1 map in staging yet. A source without a plan
    (no sources of its own) goes without: pass 2 then runs without its depth."""
    by_id = {p.view: p for p in plans}
    need = list(dict.fromkeys(v for p in todo for v in [p.view, *p.sources] if v in by_id))
    return [by_id[v] for v in need if not pfm_is_complete(Path(staging) / _pass1_file(v))]


def recount_plans(ws: Workspace, todo: list[ViewPlan], plans: list[ViewPlan], n: int) -> list[ViewPlan]:
    """Pass 3's plans: each pending view with, as its sources, its ``n`` best pair.txt views that
    have a plan (their final maps vote; classic/recount.neighbours)."""
    from .classic.recount import neighbours

    by_id = {p.view: p for p in plans}
    pairs = ws.pairs()
    out = []
    for p in todo:
        nb = neighbours([s for s, _ in pairs.get(p.view, [])], p.view, by_id, n)
        views = [p.view, *nb]
        out.append(replace(p, sources=nb, cams={u: by_id[u].cams[u] for u in views},
                           sizes={u: by_id[u].sizes[u] for u in views}))
    return out


def pass2_todo(staging: Path, third: list[ViewPlan], plans: list[ViewPlan]) -> list[ViewPlan]:
    """The views pass 2 of a three-pass method still has to compute: each pending view and its
    pass-3 neighbours, without pass-2 maps in staging yet."""
    by_id = {p.view: p for p in plans}
    need = list(dict.fromkeys(v for p in third for v in [p.view, *p.sources]))
    return [by_id[v] for v in need if not all(pfm_is_complete(Path(staging) / f) for f in _pass2_files(v))]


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
    """Two-pass methods: "pass1" writes pass-1 depth into staging, "pass2" refines with it (into staging
    when a "pass3" recounts the confidence against the neighbours' pass-2 maps); None = one pass."""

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
                self._run_phase(ws, out, predict, p, device)
            return [p.view for p in batch]
        batched = getattr(predict, "predict_batch", None) if len(batch) > 1 else None
        samples = [prepare_sample(ws, p, self.conf, device) for p in batch]
        results = batched(samples) if batched else [predict(s) for s in samples]
        for s, r in zip(samples, results):
            write_result(out, s, r)
        return [p.view for p in batch]


    def _run_phase(self, ws: Workspace, out, predict, p: ViewPlan, device: torch.device) -> None:
        # pass 3's neighbours vote with their depth maps: their images are not read
        s = prepare_sample(ws, p, self.conf, device, source_images=self.phase != "pass3")
        if self.phase == "pass1":
            h, w = s["valid_hw"]
            d = np.nan_to_num(predict(s)["depth"].detach().float().cpu().numpy()[:h, :w], nan=0.0, posinf=0.0,
                              neginf=0.0)
            write_pfm(out.out(_pass1_file(p.view)), np.ascontiguousarray(np.maximum(d, 0)).astype(np.float32))
            return
        padded = tuple(s["imgs"].shape[-2:])
        if self.phase == "pass3":  # the sources are the neighbours whose pass-2 maps vote
            depth, conf2 = (read_padded(Path(self.staging) / f, s["valid_hw"], padded, device) for f in _pass2_files(p.view))
            if depth is None or conf2 is None:
                raise GomvsError(f"{self.staging}: pass-2 maps of view {view_name(p.view)} are missing; rerun")
            nbs = [read_padded(Path(self.staging) / _pass2_files(u)[0], s["valid_hw"], padded, device) for u in p.sources]
            write_result(out, s, predict.recount(s, depth, conf2, nbs))
            return
        depth1 = read_pass1(self.staging, p.view, s["valid_hw"], padded, device)
        if depth1 is None:
            raise GomvsError(f"{self.staging}: pass-1 depth of view {view_name(p.view)} is missing; rerun")
        srcs = [read_pass1(self.staging, u, s["valid_hw"], padded, device) for u in p.sources]
        r = predict.refine(s, depth1, srcs)
        if getattr(predict, "recount", None) is None:
            write_result(out, s, r)
            return
        h, w = s["valid_hw"]  # pass 3 follows: the maps stay in staging, confidence first, depth last
        for f, t in zip(_pass2_files(p.view)[::-1], (r["confidence"], r["depth"])):
            a = np.nan_to_num(t.detach().float().cpu().numpy()[:h, :w], nan=0.0, posinf=0.0, neginf=0.0)
            write_pfm(out.out(f), np.ascontiguousarray(np.maximum(a, 0)).astype(np.float32))


def job_device(conf: DepthConf, plan: parallel.Plan, device: torch.device) -> str:
    """The device a job asks for: the driver's choice locally; on Ray "auto" is left to each node."""
    if plan.backend == "ray":
        return "auto" if conf.device == "auto" else device.type
    return str(device)


def wants_gpu(conf: DepthConf, plan: parallel.Plan, device: torch.device) -> bool | None:
    if plan.backend == "ray" and conf.device == "auto":
        return None  # a GPU per task when the cluster has GPUs
    return device.type == "cuda"


def check_complete(staging: Path, views: list[int], files=_files, what: str = "the depth") -> None:
    """Every view's PFMs (``files(v)``) are whole where the driver reads them (a node's write on shared
    storage that did not arrive is recomputed by the rerun, never committed). Also run between the
    passes of the training-free method: the next pass would otherwise go on without a missing map."""
    bad = [v for v in views if not all(pfm_is_complete(Path(staging) / f) for f in files(v))]
    for v in bad:
        for f in files(v):
            (Path(staging) / f).unlink(missing_ok=True)
    if bad:
        raise GomvsError(f"{staging}: {what} of {len(bad)} view(s) (e.g. {view_name(bad[0])}) did not arrive "
                         "complete; is the workspace on storage every node shares? rerun to compute them")
