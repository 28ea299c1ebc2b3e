"""The training loop: Adam + warm-up/multi-step lr (the release's schedule), mixed precision, gradient
accumulation, DDP (torchrun), resumable checkpoints, validation, NaN guard.

One optimizer step = ``accum`` micro-batches of ``batch_size`` samples on each of ``world`` processes.
Everything random is a function of (seed, step), so a resumed run reproduces an uninterrupted one.
"""

from __future__ import annotations

import bisect
import math
import os
import time
from contextlib import nullcontext
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import default_collate

from pipelines import log
from pipelines.depth.gomvs_net import GoMVS
from pipelines.errors import GomvsError

from . import checkpoints as ck
from .augment import TrainingSamples, prepare
from .config import TrainConf, parse_lrepochs, resolve, to_json
from .loaders import StepBatchSampler, augmentation, build_datasets, make_loader, steps_per_epoch, to_device
from .loss import depth_metrics, gomvs_loss
from .progress import Progress, write_record


# ----------------------------------------------------------------------------------------- setup
class Dist:
    """Process-group facts; world = 1 without torchrun."""

    def __init__(self, device_pref: str) -> None:
        self.world = int(os.environ.get("WORLD_SIZE", "1"))
        self.rank = int(os.environ.get("RANK", "0"))
        self.local = int(os.environ.get("LOCAL_RANK", "0"))
        cuda = torch.cuda.is_available() and device_pref in ("auto", "cuda")
        if device_pref == "cuda" and not torch.cuda.is_available():
            raise GomvsError("--device cuda: no CUDA device is visible; use --device cpu")
        self.device = torch.device(f"cuda:{self.local}" if cuda else "cpu")
        if cuda:
            torch.cuda.set_device(self.device)
        if self.world > 1 and not dist.is_initialized():
            dist.init_process_group("nccl" if cuda else "gloo")

    @property
    def main(self) -> bool:
        return self.rank == 0

    def all_finite(self, x: torch.Tensor) -> bool:
        ok = torch.isfinite(x).all().float().reshape(1)
        if self.world > 1:
            dist.all_reduce(ok, op=dist.ReduceOp.MIN)
        return bool(ok.item() > 0)

    def mean(self, x: torch.Tensor) -> torch.Tensor:
        if self.world > 1:
            x = x.clone()
            dist.all_reduce(x)
            x /= self.world
        return x


def lr_factor(step: int, spe: int, milestones: list[float], gamma: float, warmup: int, warmup_factor: float) -> float:
    """The release's WarmupMultiStepLR evaluated at iteration ``step``: linear warm-up from
    ``warmup_factor`` over ``warmup`` iterations, times ``gamma`` per milestone epoch passed."""
    f = gamma ** bisect.bisect_right([m * spe for m in milestones], step)
    if step < warmup:
        a = step / warmup
        f *= warmup_factor * (1 - a) + a
    return f


def autocast_for(precision: str, device: torch.device):
    if precision == "fp32":
        return nullcontext()
    if precision == "fp16" and device.type != "cuda":
        raise GomvsError("--precision fp16 needs a CUDA GPU (loss scaling); use bf16 or fp32 on CPU")
    dtype = torch.bfloat16 if precision == "bf16" else torch.float16
    if device.type == "cpu":
        # torch 2.13's oneDNN aborts the process ("double free") in the bf16 backward of this network;
        # the native kernels are correct (and on CPUs without AMX bf16 is slower than fp32 anyway).
        torch.backends.mkldnn.enabled = False
        log.warn("bf16 training on CPU runs without oneDNN (it crashes in the bf16 backward); fp32 is "
                 "usually faster on CPU")
    return torch.autocast(device.type, dtype=dtype)


# ----------------------------------------------------------------------------------------- steps
def _normals_fn():
    from pipelines.normals.from_depth import normals_from_depth

    return lambda depth, K: normals_from_depth(depth.float(), K.float())


def forward(model, batch: dict, without_normals: bool = False):
    """Network outputs for a batch; ``without_normals`` runs the no-normal-map path of `gomvs depth`."""
    if without_normals:
        return model(batch["imgs"], batch["proj"], batch["depth_values"], None, normal_fn=_normals_fn())
    return model(batch["imgs"], batch["proj"], batch["depth_values"], batch["normal"])


def _metrics(out: dict, batch: dict, loss: torch.Tensor, parts: dict) -> dict:
    m = depth_metrics(out["stage3"]["depth"], batch["depth"]["stage3"], batch["mask"]["stage3"])
    m.update(loss=loss.item(), **{f"ce{i + 1}": parts[s].item() for i, s in enumerate(("stage1", "stage2", "stage3"))})
    return m


@torch.no_grad()
def validate(model, samples: list[dict], conf: TrainConf, device, amp) -> dict:
    """Mean loss and depth metrics over the held-out samples (eval-mode BN, no augmentation)."""
    net = ck.unwrap(model)
    was_training = net.training
    net.eval()
    rows = []
    for i in range(0, len(samples), conf.batch_size):
        batch = to_device(default_collate(samples[i:i + conf.batch_size]), device)
        with amp:
            out = forward(net, batch)
        loss, parts = gomvs_loss(out, batch["depth"], batch["mask"], conf.loss_weights, conf.mask_out_of_range)
        rows.append(_metrics(out, batch, loss, parts))
    net.train(was_training)
    return {k: float(np.nanmean([r[k] for r in rows])) for k in rows[0]} if rows else {}


# ----------------------------------------------------------------------------------------- run
def train(conf: TrainConf, train_set=None, val_set=None) -> dict:
    """Train per ``conf``; returns the training record (also written to ``out/train_record.json``).

    ``train_set`` / ``val_set`` replace the datasets ``conf`` names (raw-sample datasets, see
    datasets.py): for programmatic use and tests."""
    conf = resolve(conf)
    if conf.threads > 0:
        torch.set_num_threads(conf.threads)
    d = Dist(conf.device)
    out = Path(conf.out)
    if d.main:
        out.mkdir(parents=True, exist_ok=True)
    amp = autocast_for(conf.precision, d.device)
    timer = log.Timer()

    # data
    if train_set is None:
        train_set, built_val, shuffle = build_datasets(conf)
        val_set = built_val if val_set is None else val_set
    else:
        shuffle = getattr(train_set, "shuffle", True)
    samples = TrainingSamples(train_set, conf.size, augmentation(conf), conf.seed, shuffle=shuffle)
    spe = steps_per_epoch(len(train_set), conf, d.world) if shuffle else None
    if conf.epochs is not None:
        if spe is None:
            raise GomvsError("synthetic data has no epochs (every sample is a new scene); give --steps")
        total = conf.epochs * spe
    else:
        total = conf.steps
        spe = max(1, total // conf.schedule_epochs) if conf.data == "synthetic" or spe is None else spe
    milestones, gamma = parse_lrepochs(conf.lrepochs)
    warmup = min(conf.warmup_iters, max(1, total // 10))

    # model and optimizer
    torch.manual_seed(conf.seed)
    model = GoMVS(conf.ndepths, conf.interval_ratios)
    if conf.gcp_max_elems is not None:
        model.configure(impl=conf.gcp_impl, max_elems=conf.gcp_max_elems)
    else:
        model.configure(impl=conf.gcp_impl)
    start, history, val_history = 0, [], []
    ckpt = None
    if conf.resume is not None:
        ckpt = ck.load_full(conf.resume)
        ck.load_weights(model, conf.resume)
        start, history = int(ckpt["step"]), list(ckpt.get("history", []))
        val_history = list(ckpt.get("val_history") or [])
        _warn_changes(ckpt.get("config") or {}, conf)
    elif conf.init is not None:
        ck.load_weights(model, conf.init)
    model.to(d.device).train()
    if d.world > 1:
        if d.device.type == "cuda" and conf.sync_bn:
            model = torch.nn.SyncBatchNorm.convert_sync_batchnorm(model)
        # find_unused_parameters: the view-weight net's output is detached (as in the release), so its
        # parameters never get a gradient and DDP must not wait for them.
        model = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[d.local] if d.device.type == "cuda" else None, find_unused_parameters=True)
    optimizer = torch.optim.Adam(model.parameters(), lr=conf.lr, betas=(0.9, 0.999), weight_decay=conf.weight_decay)
    scaler = torch.amp.GradScaler("cuda", enabled=conf.precision == "fp16")
    if ckpt is not None:
        optimizer.load_state_dict(ckpt["optimizer"])
        if ckpt.get("scaler") and scaler.is_enabled():
            scaler.load_state_dict(ckpt["scaler"])
    if start >= total:
        raise GomvsError(f"{conf.resume}: already at step {start} of {total}; raise --steps/--epochs to go on")

    # held-out samples, prepared once (no augmentation)
    val_samples = []
    if val_set is not None and d.main and conf.val_samples > 0:
        n = min(conf.val_samples, len(val_set))
        picks = np.linspace(0, len(val_set) - 1, n).round().astype(int) if n else []
        val_samples = [prepare(val_set[int(i)], conf.size) for i in picks]

    sampler = StepBatchSampler(start, total, conf.batch_size, conf.accum, d.world, d.rank)
    loader = make_loader(samples, sampler, conf.workers, d.device.type == "cuda")
    it = iter(loader)
    conf_json = to_json(conf)
    progress = Progress(total, start, conf.log_every, d.main)
    if d.main:
        log.logger.info(f"training {conf.data}: steps {start}..{total}, {conf.batch_size * conf.accum * d.world} "
                        f"samples/step, {conf.size[0]}x{conf.size[1]}, {conf.views} views, {conf.precision}, "
                        f"{d.device} x{d.world}")
    ema = None
    last_good = None
    status = "done"
    t_train = time.perf_counter()

    def save_ckpt(step_done: int, numbered: bool) -> Path:
        epoch = step_done // spe
        # Bounded size on long runs: every step of the last 2000, every 50th before.
        history[:] = [r for r in history if r["step"] % 50 == 0 or r["step"] > step_done - 2000]
        state = (model, optimizer, scaler, step_done, epoch, conf_json, history, val_history)
        if numbered:
            ck.save(out / f"model_{step_done:07d}.ckpt", *state)
            ck.prune(out, conf.keep)
        ck.save(out / "last.ckpt", *state)
        return out / "last.ckpt"

    step = start
    try:
        for step in range(start, total):
            lr = conf.lr * lr_factor(step, spe, milestones, gamma, warmup, conf.warmup_factor)
            for g in optimizer.param_groups:
                g["lr"] = lr
            optimizer.zero_grad(set_to_none=True)
            rows = []
            for a in range(conf.accum):
                batch = to_device(next(it), d.device)
                sync = nullcontext() if (d.world == 1 or a == conf.accum - 1) else model.no_sync()
                drop = conf.normal_drop > 0 and np.random.default_rng([conf.seed, 2, step, a]).random() < conf.normal_drop
                with sync:
                    with amp:
                        outp = forward(model, batch, without_normals=drop)
                    loss, parts = gomvs_loss(outp, batch["depth"], batch["mask"], conf.loss_weights,
                                             conf.mask_out_of_range)
                    if not d.all_finite(loss.detach()):
                        raise _NonFinite(step, batch["id"], f"loss is {loss.item()}")
                    scaler.scale(loss / conf.accum).backward()
                rows.append(_metrics(outp, batch, loss.detach(), parts))
                del outp, loss
            scaler.unscale_(optimizer)
            gnorm = torch.nn.utils.clip_grad_norm_(model.parameters(), conf.grad_clip if conf.grad_clip > 0 else math.inf)
            if not scaler.is_enabled() and not d.all_finite(gnorm.detach().reshape(1)):
                raise _NonFinite(step, batch["id"], "the gradient is not finite")
            scaler.step(optimizer)  # fp16: skips the step on inf gradients and lowers the scale
            scaler.update()
            row = {k: float(np.nanmean([r[k] for r in rows])) for k in rows[0]}
            row["loss"] = float(d.mean(torch.tensor([row["loss"]], device=d.device)).item())
            row.update(step=step + 1, lr=lr)
            history.append(row)
            ema = row["loss"] if ema is None else 0.9 * ema + 0.1 * row["loss"]
            progress.update(step + 1, row, ema)
            done = step + 1
            if val_samples and conf.val_every and done % conf.val_every == 0 and done < total:
                v = validate(model, val_samples, conf, d.device, amp)
                val_history.append(dict(v, step=done))
                progress.note(f"validation at step {done}: loss {v['loss']:.4f}, |err| {v['abs']:.4g}, "
                              f"rel {v['rel_median']:.2%}, within 1% {v['within_1pct']:.1%}")
            if d.main and conf.save_every and done % conf.save_every == 0 and done < total:
                last_good = save_ckpt(done, numbered=True)
            if conf.time_limit > 0 and done < total:
                late = torch.tensor([float(timer.elapsed > conf.time_limit * 60)], device=d.device)
                if d.world > 1:
                    dist.all_reduce(late, op=dist.ReduceOp.MAX)
                if late.item() > 0:
                    status = f"stopped: time limit ({conf.time_limit:g} min) at step {done} of {total}"
                    progress.note(status)
                    break
    except torch.cuda.OutOfMemoryError:
        progress.close()
        raise GomvsError(f"out of GPU memory at step {step + 1}; lower --batch-size (use --accum for the "
                         f"same effective batch), --size or --views; last checkpoint: {last_good}") from None
    except _NonFinite as e:
        progress.close()
        status = f"stopped: {e.what} at step {e.step + 1}"
        if d.main:
            # The weights are still those after step e.step (this step was never applied): keep them.
            finite = all(torch.isfinite(t).all() for t in ck.unwrap(model).state_dict().values() if t.is_floating_point())
            if finite:
                last_good = save_ckpt(e.step, numbered=False)
            write_record(out, conf, d, e.step, start, timer, history, val_history, last_good, status,
                          len(train_set), planned=total)
        where = f"last good checkpoint: {last_good}" if last_good else "no good checkpoint was written"
        raise GomvsError(f"{e.what} at step {e.step + 1} (batch: {', '.join(map(str, e.ids))}); training stopped; "
                         f"{where}; lower --lr or check that sample's data") from None
    progress.close()
    done = history[-1]["step"] if history else start
    train_seconds = time.perf_counter() - t_train
    if d.main and val_samples:
        v = validate(model, val_samples, conf, d.device, amp)
        val_history.append(dict(v, step=done))
        log.logger.info(f"validation at step {done}: loss {v['loss']:.4f}, |err| {v['abs']:.4g}, "
                        f"rel {v['rel_median']:.2%}, within 1% {v['within_1pct']:.1%}")
    record = None
    if d.main:
        final = save_ckpt(done, numbered=True)
        record = write_record(out, conf, d, done, start, timer, history, val_history, final, status,
                               len(train_set), train_seconds=train_seconds, planned=total)
        log.summary("train", f"{done - start} steps, final loss {record['final'].get('loss', float('nan')):.4f}",
                    timer.elapsed, str(final))
    if d.world > 1:
        dist.barrier()
    return record or {}


class _NonFinite(Exception):
    def __init__(self, step: int, ids, what: str) -> None:
        super().__init__(what)
        self.step, self.ids, self.what = step, list(ids), what


def _warn_changes(old: dict, conf: TrainConf) -> None:
    for key in ("data", "size", "views", "ndepths", "interval_ratios", "batch_size", "accum", "precision", "seed"):
        new = to_json(conf)[key]
        if key in old and old[key] != new:
            log.warn(f"resuming with {key} = {new} (the checkpoint was trained with {old[key]})")
