"""The depth stage's options: :class:`DepthConf`, its checks, and the cache key they define.

Read without torch: a cached ``gomvs reconstruct`` resolves the key and the fusion threshold from
here (the classic method's resolved options come from ``classic/options.py``, not ``classic/mvs.py``).
"""

from __future__ import annotations

import hashlib
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

from .. import parallel
from ..errors import GomvsError
from .views import BASE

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
    num_views: int | None = None
    """Views per sample: the reference plus num_views-1 sources from pair.txt. None = the method's
    own: 5 for the network (official test), 1 + ClassicConf.sources for the training-free ones."""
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


def resolve_method(conf: DepthConf) -> str:
    if conf.method not in METHODS:
        raise GomvsError(f"unknown depth method '{conf.method}'; choose one of {', '.join(METHODS)}")
    if conf.method == "auto":
        return "gomvs" if conf.weights else "classic"
    return conf.method


# The release thresholds the product of the three stage probabilities at 0.03 (gomvs.md 3.4).
GOMVS_FUSION_CONF = 0.03


def views_per_sample(conf: DepthConf, method: str) -> int:
    """conf.num_views, or the method's own when it is None (see DepthConf.num_views)."""
    if conf.num_views is not None:
        return conf.num_views
    if method in ("classic", "classic-sweep"):
        from .classic.options import conf_for  # not .mvs: a cache hit must not load torch

        return 1 + conf_for(replace(conf, method=method)).sources
    return 5


def fusion_conf_thresh(conf: DepthConf, method: str) -> float:
    """The confidence threshold fusion should default to for this method's maps (in the manifest)."""
    if method in ("classic", "classic-sweep"):
        from .classic.options import conf_for

        return conf_for(replace(conf, method=method)).fusion_thresh
    return GOMVS_FUSION_CONF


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


def _on_cuda(device: str) -> bool:
    """Whether the depth stage runs on CUDA, as stage.resolve_device resolves ``device``. Only "auto"
    needs torch (bf16 with weights asked for: the network loads torch anyway when it computes)."""
    if device == "auto":
        import torch

        return torch.cuda.is_available()
    return device.startswith("cuda")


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
    if method == "gomvs" and conf.precision == "bf16" and not _on_cuda(conf.device):
        from .gomvs_net.cpu_features import cpu_bf16_native  # torch-free

        if not cpu_bf16_native():
            # bf16 asked for on a CPU that runs it as float32 (backend.effective_precision): other maps
            # than bf16 gives where it is native, so another key (only here: other keys stay as they were)
            opts["cpu_bf16"] = False
    if method in ("classic", "classic-sweep"):
        # The resolved options, defaults included: a new default in a later release must re-key the
        # maps an older one cached (method_options holds only what the user typed).
        from .classic.options import conf_for  # not .mvs: a cache hit must not load torch

        resolved = asdict(conf_for(replace(conf, method=method)))
        resolved.pop("threads")  # how many threads compute it, not what is computed
        opts["classic"] = _read_fields(resolved, views_per_sample(conf, method) - 1)
        # What was typed is in the resolved options; typing a default (or an unread field) is a hit.
        opts["method_options"] = {}
    return opts


def _read_fields(resolved: dict, n_sources: int) -> dict:
    """The resolved ClassicConf with the fields below set to what they mean for the maps: `sources`
    and `sweep_sources` to their effective counts, the third pass's fields (without a third pass),
    `sweep_sources` (one pass) and `extra_*` (no sources past the sweep's) to their defaults, so that
    two runs that compute the same maps share one key (review 7, item 7), and the defaults' key stays
    as it was. Other unread fields stay in as given (e.g. `fusion_threshold`, which goes to the
    manifest that fusion reads)."""
    from .classic.options import ClassicConf

    default = asdict(ClassicConf())
    out = dict(resolved)
    out["sources"] = n_sources  # sources only sizes the sample, and num_views (in the key) is that size
    if out["passes"] == 1:  # the one-pass sweep: no subset to sweep, no third pass
        unread = [k for k in out if k == "sweep_sources" or k.startswith(("recount", "extra_"))]
    else:  # the sweep takes the first sweep_sources (0 or more than there are: all of them)
        out["sweep_sources"] = min(out["sweep_sources"] or n_sources, n_sources)
        unread = [k for k in out if k.startswith("recount_")] if out["recount"] == "off" else []
        # extra_*: how pass 2 treats the sources past the sweep's (none: unread)
        unread += ([k for k in out if k.startswith("extra_")] if out["sweep_sources"] >= n_sources else
                   ["extra_reach"] if out["extra_vis"] == "all" or not out["refine"] else [])
    for k in unread:
        out[k] = default[k]
    out["pm_max_cost"] = min(out["pm_max_cost"], 2.0)  # every value from 2 up is off (review 10, item 4)
    if out["pm_max_cost"] < 2.0 and out["pm_check"]:
        # f9a93cf: the gate judges only pixels that took a carried plane (before, also those pm_check
        # rejected): other maps for the same fields, so maps cached before it must not be a hit
        out["pm_gate"] = "taken"
    # A field added after the key's first format, at the value that computes what keys without it
    # computed, is left out, so adding it does not re-key every cached workspace (review 8, item 1).
    for k, same_as_before in ADDED_FIELDS.items():
        if out.get(k) == same_as_before:
            out.pop(k)
    return out


# ClassicConf fields newer than the depth key they would otherwise change, each with its old behaviour
# (not its default: a later default that computes something else must re-key).
ADDED_FIELDS = {"extra_vis": "all", "extra_reach": 3, "extra_margin": 0.0, "pm_max_cost": 2.0,
                "var_floor_sigma": 0.0, "pm_view_gap": 0.0}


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
    if conf.num_views is not None and conf.num_views < 2:
        raise GomvsError("--num-views must be at least 2 (the reference and one source)")
    if conf.batch_size < 1:
        raise GomvsError("--batch-size must be at least 1")
    if len(conf.ndepths) != 3 or len(conf.interval_ratios) != 3 or min(conf.ndepths) < 2:
        raise GomvsError("--ndepths / --interval-ratios need three values each (ndepths >= 2)")
    if min(conf.max_size) < BASE:
        raise GomvsError(f"--max-size must be at least {BASE}x{BASE}")
    parallel.validate(conf.parallel)
