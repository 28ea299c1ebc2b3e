"""Training checkpoints in the official format: ``{"model": state_dict, "optimizer": ..., "epoch": ...}``.

``ckpt["model"]`` holds exactly the release's parameter names (no DDP ``module.`` prefix), so
``gomvs depth --weights`` loads it with strict=True; the other keys are what resuming needs.
"""

from __future__ import annotations

from pathlib import Path

import torch

from pipelines.depth.gomvs_net.checkpoint import check_state_dict, read_state_dict
from pipelines.errors import GomvsError
from pipelines.io import atomic_save

FORMAT = "gomvs-train-1"


def unwrap(model: torch.nn.Module) -> torch.nn.Module:
    return model.module if hasattr(model, "module") else model


def save(path: Path, model, optimizer, scaler, step: int, epoch: float, conf_json: dict, history: list,
         val_history: list | None = None) -> None:
    """Write atomically (temp file + rename): an interrupted save never leaves a broken checkpoint."""
    state = {
        "model": unwrap(model).state_dict(),
        "optimizer": optimizer.state_dict(),
        "scaler": scaler.state_dict() if scaler is not None and scaler.is_enabled() else None,
        "epoch": epoch,
        "step": step,
        "format": FORMAT,
        "config": conf_json,
        "history": history,
        "val_history": val_history or [],
        "torch": str(torch.__version__),
    }
    atomic_save(Path(path), lambda p: torch.save(state, p))


def load_weights(model: torch.nn.Module, path: Path) -> None:
    """Strict load of ``ckpt["model"]``; a checkpoint of another architecture fails with one line."""
    sd = read_state_dict(path)
    check_state_dict(unwrap(model), sd, path)
    unwrap(model).load_state_dict(sd, strict=True)


def load_full(path: Path) -> dict:
    """A whole training checkpoint (for --resume): model + optimizer + step + history."""
    path = Path(path)
    if not path.is_file():
        raise GomvsError(f"{path}: checkpoint not found; give --resume a .ckpt written by gomvs train")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        raise GomvsError(f"{path}: not a readable PyTorch checkpoint ({e.__class__.__name__})") from None
    if not isinstance(ckpt, dict) or "model" not in ckpt or "optimizer" not in ckpt or "step" not in ckpt:
        raise GomvsError(f"{path}: not a resumable training checkpoint (needs model, optimizer, step); "
                         "to start from its weights use --init instead")
    return ckpt


def prune(out: Path, keep: int) -> None:
    """Keep the ``keep`` newest numbered checkpoints (model_XXXXXXX.ckpt)."""
    ckpts = sorted(Path(out).glob("model_*.ckpt"))
    for p in ckpts[:-keep] if keep > 0 else []:
        p.unlink(missing_ok=True)
