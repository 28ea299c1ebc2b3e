"""Training configuration and the per-dataset presets of the release (gomvs.md 1.10)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

from pipelines.errors import GomvsError

# What the release's scripts use per dataset; any field the user sets wins. Synthetic: ours.
PRESETS = {
    "dtu": dict(views=5, size=(640, 512), lr=1e-3, lrepochs="6,8,12:2", epochs=16, interval_ratios=(4.0, 1.0, 0.5),
                interval_scale=1.06),
    "blendedmvs": dict(views=9, size=(768, 576), lr=2e-4, lrepochs="6,10,14:2", epochs=16,
                       interval_ratios=(4.0, 1.0, 0.25), interval_scale=1.0),
    "synthetic": dict(views=5, size=(320, 256), lr=1e-3, lrepochs="6,8,12:2", steps=2000,
                      interval_ratios=(4.0, 1.0, 0.5), interval_scale=1.0),
}


@dataclass
class TrainConf:
    """Everything a training run depends on. ``None`` = the dataset's preset (PRESETS)."""

    data: str = "synthetic"  # synthetic | dtu | blendedmvs
    out: Path = Path("runs/train")  # checkpoints, train_record.json
    root: Path | None = None  # dataset folder (dtu, blendedmvs)
    normals: Path | None = None  # normal maps folder; None = ROOT/normals if present, else from GT depth
    scans: list[str] | None = None  # training scans (default: all found minus validation scans)
    val_scans: list[str] | None = None  # held-out scans (default: the dataset's usual validation scans)
    # length of the run: exactly one of steps / epochs (None = preset)
    steps: int | None = None  # optimizer steps
    epochs: int | None = None  # passes over the training set
    schedule_epochs: int = 16  # step-based runs: the lr milestones are placed as if the run had this many epochs
    # optimisation (release: Adam(0.9, 0.999), wd 1e-4, warm-up 500 it from 1/3, halve at lrepochs)
    batch_size: int = 1  # samples per process per micro-batch
    accum: int = 1  # micro-batches accumulated per optimizer step
    lr: float | None = None
    weight_decay: float = 1e-4
    lrepochs: str | None = None  # "6,8,12:2": divide the lr by 2 at epochs 6, 8, 12
    warmup_iters: int = 500  # capped at a tenth of the run so short runs are not all warm-up
    warmup_factor: float = 1.0 / 3.0
    grad_clip: float = 0.0  # max gradient norm; 0 = off (the release does not clip)
    # network and data
    views: int | None = None
    size: tuple[int, int] | None = None  # (W, H), multiples of 32
    ndepths: tuple[int, int, int] = (48, 32, 8)
    interval_ratios: tuple[float, float, float] | None = None
    interval_scale: float | None = None
    loss_weights: tuple[float, float, float] = (1.0, 1.0, 1.0)
    mask_out_of_range: bool = False  # drop GT outside a stage's hypothesis range (the release snaps it)
    # augmentation (the release has none; synthetic defaults to mild jitter)
    aug_scale: tuple[float, float] = (1.0, 1.0)
    aug_jitter: float | None = None
    aug_noise: float = 0.0
    # synthetic data
    synth_kind: str = "mix"  # object | street | room | mix
    synth_scenes: int = 0  # 0 = a new scene for every sample; N = cycle through N scenes
    normal_noise: float = 0.05  # std of the smooth perturbation added to GT normals
    normal_drop: float | None = None  # probability of a step without normal maps (the network then uses
    # fronto-parallel stage-1 normals and normals of the coarser depth, as `gomvs depth` does without
    # normal maps); None = 0.25 synthetic, 0 otherwise (the release always has normals)
    # run control
    precision: str = "fp32"  # fp32 | bf16 | fp16 (fp16: CUDA only, with loss scaling)
    device: str = "auto"  # auto | cpu | cuda
    resume: Path | None = None  # continue a run: model, optimizer, step, history
    init: Path | None = None  # start from these weights (fine-tuning), fresh optimizer
    time_limit: float = 0.0  # minutes; stop (checkpoint, validate, record) when exceeded; 0 = none
    val_every: int = 0  # steps between validation passes; 0 = only at the end
    val_samples: int = 8  # held-out samples per validation pass
    save_every: int = 0  # steps between checkpoints; 0 = only at the end
    keep: int = 3  # numbered checkpoints kept (last.ckpt is always kept)
    log_every: int = 10  # steps between log lines when stderr is not a terminal
    seed: int = 1
    workers: int = 0  # data-loader worker processes
    threads: int = 0  # torch CPU threads; 0 = torch's default (1 is fastest on a busy shared CPU)
    sync_bn: bool = True  # DDP: SyncBatchNorm across GPUs as the release
    # GCP implementation for training: "reference" (one grid_sample; fast, autograd-safe backward) |
    # "banded" (bounded memory; its backward fails in the current network code, so not on the CLI)
    gcp_impl: str = "reference"
    gcp_max_elems: int | None = None  # banded GCP's band budget (elements), None = its default
    command: str = ""  # the command line, for the record
    extra: dict = field(default_factory=dict)


def resolve(conf: TrainConf) -> TrainConf:
    """Fill preset fields and validate; returns a new TrainConf with no ``None`` run fields left."""
    if conf.data not in PRESETS:
        raise GomvsError(f"--data {conf.data}: choose one of {', '.join(PRESETS)}")
    p = PRESETS[conf.data]
    c = dataclasses.replace(conf)
    for key in ("views", "size", "lr", "lrepochs", "interval_ratios", "interval_scale"):
        if getattr(c, key) is None:
            setattr(c, key, p[key])
    if c.aug_jitter is None:
        c.aug_jitter = 0.1 if c.data == "synthetic" else 0.0
    if c.normal_drop is None:
        c.normal_drop = 0.25 if c.data == "synthetic" else 0.0
    if c.steps is None and c.epochs is None:
        if "steps" in p:
            c.steps = p["steps"]
        else:
            c.epochs = p["epochs"]
    if c.steps is not None and c.epochs is not None:
        raise GomvsError("give --steps or --epochs, not both")
    if c.data != "synthetic" and c.root is None:
        raise GomvsError(f"--data {c.data} needs --root DIR (the dataset folder)")
    W, H = c.size
    if W % 32 or H % 32 or W <= 0 or H <= 0:
        raise GomvsError(f"--size {W}x{H}: width and height must be positive multiples of 32")
    if c.views < 2:
        raise GomvsError(f"--views {c.views}: need the reference and at least one source view")
    if c.precision not in ("fp32", "bf16", "fp16"):
        raise GomvsError(f"--precision {c.precision}: choose fp32, bf16 or fp16")
    if c.batch_size < 1 or c.accum < 1:
        raise GomvsError("--batch-size and --accum must be at least 1")
    lo, hi = c.aug_scale
    if not (1.0 <= lo <= hi):
        raise GomvsError(f"--aug-scale {lo},{hi}: need 1 <= lo <= hi (zoom in; the crop must stay covered)")
    if c.resume is not None and c.init is not None:
        raise GomvsError("give --resume (continue a run) or --init (start from weights), not both")
    parse_lrepochs(c.lrepochs)
    if len(c.ndepths) != 3 or len(c.interval_ratios) != 3:
        raise GomvsError("--ndepths and --depth-inter-r take three values (one per stage)")
    return c


def parse_lrepochs(spec: str) -> tuple[list[float], float]:
    """'6,8,12:2' -> ([6, 8, 12], 0.5)."""
    try:
        ms, gamma = spec.split(":")
        milestones = [float(m) for m in ms.split(",") if m.strip()]
        return milestones, 1.0 / float(gamma)
    except (ValueError, ZeroDivisionError):
        raise GomvsError(f"--lrepochs '{spec}': expected milestones and a divisor like 6,8,12:2") from None


def to_json(conf: TrainConf) -> dict:
    """JSON-able view of the config (for checkpoints and the training record)."""
    out = {}
    for f in dataclasses.fields(conf):
        v = getattr(conf, f.name)
        if isinstance(v, Path):
            v = str(v)
        elif isinstance(v, tuple):
            v = list(v)
        out[f.name] = v
    return out
