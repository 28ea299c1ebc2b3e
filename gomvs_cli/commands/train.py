"""`gomvs train`: train or fine-tune the GoMVS network (DTU, BlendedMVS, synthetic scenes)."""

from __future__ import annotations

import shlex
import sys
from pathlib import Path

import click

from pipelines.errors import GomvsError


def _size(spec: str | None) -> tuple[int, int] | None:
    if spec is None:
        return None
    try:
        w, h = (int(v) for v in spec.lower().split("x"))
    except ValueError:
        raise GomvsError(f"--size '{spec}': expected WxH, e.g. 320x256") from None
    return w, h


def _floats(spec: str | None, n: int, name: str):
    if spec is None:
        return None
    try:
        vals = tuple(float(v) for v in spec.split(","))
    except ValueError:
        raise GomvsError(f"{name} '{spec}': expected {n} comma-separated numbers") from None
    if len(vals) != n:
        raise GomvsError(f"{name} '{spec}': expected {n} comma-separated numbers")
    return vals


def _list(spec: str | None) -> list[str] | None:
    return None if spec is None else [s.strip() for s in spec.split(",") if s.strip()]


@click.command("train")
@click.option("--data", type=click.Choice(["synthetic", "dtu", "blendedmvs"]), default="synthetic",
              show_default=True,
              help="Training data: synthetic scenes rendered on the fly (no download), the DTU training set "
                   "(MVSNet layout: Rectified/, Cameras/, Depths_raw/) or BlendedMVS (low-res).")
@click.option("--root", type=click.Path(path_type=Path), help="Dataset folder (dtu, blendedmvs).")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), required=True,
              help="Output folder: model_XXXXXXX.ckpt, last.ckpt, train_record.json.")
@click.option("--normals", type=click.Path(path_type=Path),
              help="Normal maps folder (GoMVS layout: {scan}_train/NNNNNN_normal.npy for DTU, {scan}/... for "
                   "BlendedMVS). Default ROOT/normals; without one, normals come from the GT depth.")
@click.option("--scans",
              help="Comma-separated training scans (default: all found except the validation scans).")
@click.option("--val-scans",
              help="Comma-separated held-out scans for validation (default: the dataset's usual ones).")
@click.option("--steps", type=int, help="Optimizer steps to train for (synthetic default 2000).")
@click.option("--epochs", type=int,
              help="Passes over the training set (DTU/BlendedMVS default 16, as the release).")
@click.option("--batch-size", type=int, default=1, show_default=True,
              help="Samples per GPU (or CPU) per micro-batch.")
@click.option("--accum", type=int, default=1, show_default=True,
              help="Gradient accumulation: micro-batches per optimizer step.")
@click.option("--lr", type=float, help="Learning rate (default: 1e-3; BlendedMVS fine-tuning 2e-4).")
@click.option("--lrepochs", help="LR milestones and divisor, e.g. 6,8,12:2 (halve at epochs 6, 8, 12). "
                                 "Step-based runs place them on --schedule-epochs virtual epochs.")
@click.option("--schedule-epochs", type=int, default=16, show_default=True,
              help="Step-based runs: the lr schedule is laid out as if the run had this many epochs.")
@click.option("--warmup", type=int, default=500, show_default=True,
              help="Linear lr warm-up iterations from 1/3 (capped at a tenth of the run).")
@click.option("--weight-decay", type=float, default=1e-4, show_default=True, help="Adam weight decay.")
@click.option("--grad-clip", type=float, default=0.0, show_default=True,
              help="Max gradient norm; 0 = no clipping.")
@click.option("--views", type=int,
              help="Views per sample, reference included (DTU 5, BlendedMVS 9, synthetic 5).")
@click.option("--size", "size", help="Training crop WxH, multiples of 32 (DTU 640x512, BlendedMVS 768x576, "
                                      "synthetic 320x256).")
@click.option("--ndepths", default="48,32,8", show_default=True, help="Hypotheses per stage.")
@click.option("--depth-inter-r", help="Interval ratios per stage (DTU 4,1,0.5; BlendedMVS 4,1,0.25).")
@click.option("--interval-scale", type=float, help="Scale of the cam file's depth interval (DTU 1.06).")
@click.option("--loss-weights", default="1,1,1", show_default=True, help="Per-stage loss weights (dlossw).")
@click.option("--mask-out-of-range", is_flag=True,
              help="Drop GT pixels outside a stage's hypothesis range from the loss "
                   "(the release snaps them).")
@click.option("--aug-scale", help="Random zoom range lo,hi, e.g. 1,1.3 (default none).")
@click.option("--aug-jitter", type=float, help="Colour jitter strength (default 0.1 synthetic, 0 otherwise).")
@click.option("--aug-noise", type=float, default=0.0, show_default=True,
              help="Pixel noise std (8-bit units).")
@click.option("--synth-kind", type=click.Choice(["mix", "object", "street", "room"]), default="mix",
              show_default=True, help="Synthetic scene kind.")
@click.option("--synth-scenes", type=int, default=0, show_default=True,
              help="Synthetic: 0 = a new random scene for every sample; N = cycle through N scenes.")
@click.option("--normal-noise", type=float, default=0.05, show_default=True,
              help="Synthetic: std of the smooth perturbation added to the exact GT normals.")
@click.option("--normal-drop", type=float,
              help="Probability of a step without normal maps (normals then come from the coarser depth, as "
                   "`gomvs depth` does without normal maps). Default 0.25 synthetic, 0 otherwise.")
@click.option("--time-limit", type=float, default=0.0, show_default=True,
              help="Minutes; when exceeded, stop cleanly (checkpoint, validation, record). 0 = none.")
@click.option("--precision", type=click.Choice(["fp32", "bf16", "fp16"]), default="fp32", show_default=True,
              help="bf16 autocast (CPU/CUDA) or fp16 autocast with loss scaling (CUDA).")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto", show_default=True,
              help="Where to train; multi-GPU: launch with torchrun --nproc_per_node N.")
@click.option("--resume", type=click.Path(path_type=Path),
              help="Continue a run from its checkpoint (model, optimizer, step).")
@click.option("--init", type=click.Path(path_type=Path),
              help="Start from these weights (fine-tuning, e.g. the official DTU checkpoint), fresh "
                   "optimizer.")
@click.option("--val-every", type=int, default=0, show_default=True,
              help="Steps between validation passes (0 = at the end).")
@click.option("--val-samples", type=int, default=8, show_default=True,
              help="Held-out samples per validation pass.")
@click.option("--save-every", type=int, default=0, show_default=True,
              help="Steps between checkpoints (0 = at the end).")
@click.option("--keep", type=int, default=3, show_default=True,
              help="Numbered checkpoints kept (plus last.ckpt).")
@click.option("--log-every", type=int, default=10, show_default=True,
              help="Steps between log lines when not on a terminal.")
@click.option("--seed", type=int, default=1, show_default=True,
              help="Seed of weights, data order and augmentation.")
@click.option("--workers", type=int, default=0, show_default=True, help="Data-loader worker processes.")
@click.option("--threads", type=int, default=0, show_default=True,
              help="Torch CPU threads (0 = default; 1 is fastest on a busy shared CPU).")
def command(**o) -> None:
    """Train or fine-tune the GoMVS network; writes checkpoints in the official format.

    \b
    Examples:
      gomvs train --data synthetic --out runs/synth --steps 2000
      gomvs train --data dtu --root dtu_training --out runs/dtu            # the release's recipe
      gomvs train --data blendedmvs --root BlendedMVS --init dtu.ckpt --out runs/bld
      torchrun --nproc_per_node 4 -m gomvs_cli.main train --data dtu --root dtu_training --out runs/dtu
    ``ckpt["model"]`` loads in ``gomvs depth --weights CKPT``.
    """
    from pipelines.train import TrainConf, run

    conf = TrainConf(
        data=o["data"], out=o["out"], root=o["root"], normals=o["normals"], scans=_list(o["scans"]),
        val_scans=_list(o["val_scans"]), steps=o["steps"], epochs=o["epochs"],
                     schedule_epochs=o["schedule_epochs"],
        batch_size=o["batch_size"], accum=o["accum"], lr=o["lr"], weight_decay=o["weight_decay"],
        lrepochs=o["lrepochs"], warmup_iters=o["warmup"], grad_clip=o["grad_clip"], views=o["views"],
        size=_size(o["size"]), ndepths=tuple(int(v) for v in _floats(o["ndepths"], 3, "--ndepths")),
        interval_ratios=_floats(o["depth_inter_r"], 3, "--depth-inter-r"), interval_scale=o["interval_scale"],
        loss_weights=_floats(o["loss_weights"], 3, "--loss-weights"),
                     mask_out_of_range=o["mask_out_of_range"],
        aug_scale=_floats(o["aug_scale"], 2, "--aug-scale") or (1.0, 1.0), aug_jitter=o["aug_jitter"],
        aug_noise=o["aug_noise"], synth_kind=o["synth_kind"], synth_scenes=o["synth_scenes"],
        normal_noise=o["normal_noise"], normal_drop=o["normal_drop"], time_limit=o["time_limit"],
                     precision=o["precision"], device=o["device"], resume=o["resume"],
        init=o["init"], val_every=o["val_every"], val_samples=o["val_samples"], save_every=o["save_every"],
        keep=o["keep"], log_every=o["log_every"], seed=o["seed"], workers=o["workers"], threads=o["threads"],
        command=" ".join(shlex.quote(a) for a in ["gomvs"] + sys.argv[1:]),
    )
    run(conf)
