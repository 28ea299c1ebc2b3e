"""Strip a training checkpoint to what `gomvs depth --weights` needs: ``{"model": state_dict}`` plus the
settings it was trained with (~6 MB in float32 instead of ~19 MB with Adam's moments).

    python -m pipelines.train.export runs/synth/last.ckpt pipelines/weights/gomvs_synth.pth
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch

from pipelines.io import atomic_save

from .checkpoints import load_full


def export_weights(src: Path, dst: Path) -> Path:
    ckpt = load_full(src)
    cfg = ckpt.get("config") or {}
    keep = {k: cfg.get(k) for k in ("data", "size", "views", "ndepths", "interval_ratios", "steps", "seed", "command")}
    state = {"model": ckpt["model"], "step": ckpt["step"], "epoch": ckpt.get("epoch"), "config": keep,
             "val_history": ckpt.get("val_history", [])[-1:]}
    atomic_save(Path(dst), lambda p: torch.save(state, p))
    return Path(dst)


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit("usage: python -m pipelines.train.export TRAIN_CKPT OUT.pth")
    print(export_weights(Path(sys.argv[1]), Path(sys.argv[2])))
