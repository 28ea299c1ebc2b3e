"""Run reporting: the progress bar (loss, depth error, lr) and ``train_record.json``."""

from __future__ import annotations

import json
import platform
from pathlib import Path

import numpy as np
import torch

from pipelines import log
from pipelines.io import atomic_write_bytes

from .config import TrainConf, to_json


class Progress:
    """A rich bar with loss / depth error / lr on a terminal; a log line every ``every`` steps otherwise."""

    def __init__(self, total: int, start: int, every: int, enabled: bool) -> None:
        self.every, self.enabled, self.bar = every, enabled, None
        if enabled and log.console.is_terminal and not log._state["quiet"]:
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                TextColumn,
                TimeElapsedColumn,
                TimeRemainingColumn,
            )
            from rich.progress import Progress as RP
            self.bar = RP(TextColumn("[bold]train"), BarColumn(), MofNCompleteColumn(),
                          TextColumn("loss {task.fields[loss]:.3f}  |err| {task.fields[err]:.4g}  "
                                     "rel {task.fields[rel]:.2%}  lr {task.fields[lr]:.2e}"),
                          TimeElapsedColumn(), TimeRemainingColumn(), console=log.console, transient=True)
            self.bar.start()
            self.task = self.bar.add_task("train", total=total, completed=start, loss=0.0, err=0.0, rel=0.0, lr=0.0)

    def update(self, step: int, row: dict, ema: float) -> None:
        if self.bar is not None:
            self.bar.update(self.task, completed=step, loss=ema, err=row["abs"], rel=row["rel_median"], lr=row["lr"])
        elif self.enabled and (step % self.every == 0):
            log.logger.info(f"step {step}: loss {ema:.4f} (this batch {row['loss']:.4f}), |err| {row['abs']:.4g}, "
                            f"rel {row['rel_median']:.2%}, lr {row['lr']:.2e}")

    def note(self, msg: str) -> None:
        if self.enabled:
            (self.bar.console.print if self.bar is not None else log.logger.info)(msg)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.stop()


def hardware(d) -> dict:
    info = {"device": str(d.device), "processes": d.world, "torch": torch.__version__,
            "cpu": platform.processor() or platform.machine(), "cpu_threads": torch.get_num_threads()}
    if d.device.type == "cuda":
        info["gpu"] = torch.cuda.get_device_name(d.device)
    return info


def write_record(out: Path, conf: TrainConf, d, total: int, start: int, timer, history: list,
                  val_history: list, ckpt: Path | None, status: str, n_train: int, train_seconds: float = 0.0,
                  planned: int | None = None) -> dict:
    """``total``: the step reached; ``planned``: the step the run was set to reach."""
    tail = history[-max(1, min(20, len(history) // 10 or 1)):] if history else []
    final = {k: float(np.nanmean([r[k] for r in tail])) for k in tail[0] if k not in ("step",)} if tail else {}
    samples = (total - start) * conf.batch_size * conf.accum * d.world
    record = {
        "command": conf.command,
        "status": status,
        "data": {"kind": conf.data, "root": str(conf.root) if conf.root else None, "train_samples": n_train,
                 "synthetic_scenes": conf.synth_scenes if conf.data == "synthetic" else None},
        "steps": total, "steps_planned": planned, "start_step": start, "samples_seen": samples,
        "hardware": hardware(d),
        "time_s": round(timer.elapsed, 1),
        "train_time_s": round(train_seconds, 1),
        "samples_per_s": round(samples / train_seconds, 3) if train_seconds else None,
        "final": final,
        "validation": val_history[-1] if val_history else None,
        "validation_history": val_history,
        "checkpoint": str(ckpt) if ckpt else None,
        "config": to_json(conf),
    }
    atomic_write_bytes(out / "train_record.json", (json.dumps(record, indent=2) + "\n").encode())
    return record
