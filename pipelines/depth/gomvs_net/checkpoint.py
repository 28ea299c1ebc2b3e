"""Load official-format checkpoints (``{"model": state_dict}``) strictly, with one-line errors."""

from __future__ import annotations

from pathlib import Path

import torch

from ...errors import GomvsError
from .model import GoMVS


def read_state_dict(path: Path | str) -> dict[str, torch.Tensor]:
    """The state dict inside a checkpoint file: ``ckpt["model"]`` (official), ``ckpt["state_dict"]`` or
    a bare state dict. DDP's ``module.`` prefix is stripped. Raises GomvsError on unreadable files."""
    path = Path(path)
    if not path.is_file():
        raise GomvsError(f"{path}: checkpoint not found; give --weights a .ckpt/.pth file")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises many types for corrupt / non-torch files
        raise GomvsError(f"{path}: not a readable PyTorch checkpoint ({e.__class__.__name__}: "
                         f"{str(e).splitlines()[0][:120] if str(e) else ''})") from None
    if isinstance(ckpt, dict) and isinstance(ckpt.get("model"), dict):
        sd = ckpt["model"]
    elif isinstance(ckpt, dict) and isinstance(ckpt.get("state_dict"), dict):
        sd = ckpt["state_dict"]
    elif isinstance(ckpt, dict) and ckpt and all(isinstance(v, torch.Tensor) for v in ckpt.values()):
        sd = ckpt
    else:
        raise GomvsError(f"{path}: no state dict in the checkpoint (expected {{'model': state_dict}})")
    if sd and all(k.startswith("module.") for k in sd):
        sd = {k[len("module."):]: v for k, v in sd.items()}
    return sd


def check_state_dict(model: torch.nn.Module, sd: dict[str, torch.Tensor], path: Path | str) -> None:
    """Raise one GomvsError line naming the first key that is missing, unexpected or of another shape."""
    own = model.state_dict()
    for k, v in own.items():  # model order, so "first" is stable and readable
        if k not in sd:
            raise GomvsError(f"{path}: checkpoint does not match the GoMVS network: missing key '{k}' "
                             f"({len(set(own) - set(sd))} missing, {len(set(sd) - set(own))} unexpected); "
                             "is it a GoMVS checkpoint?")
        got = sd[k]
        if not isinstance(got, torch.Tensor) or tuple(got.shape) != tuple(v.shape):
            shape = tuple(got.shape) if isinstance(got, torch.Tensor) else type(got).__name__
            raise GomvsError(f"{path}: checkpoint does not match the GoMVS network: key '{k}' has shape "
                             f"{shape}, expected {tuple(v.shape)}")
    for k in sd:
        if k not in own:
            raise GomvsError(f"{path}: checkpoint does not match the GoMVS network: unexpected key '{k}'")


def load_gomvs(path: Path | str, **model_kwargs) -> GoMVS:
    """Build GoMVS(**model_kwargs), load the checkpoint with strict=True, return it in eval mode."""
    model = GoMVS(**model_kwargs)
    sd = read_state_dict(path)
    check_state_dict(model, sd, path)
    model.load_state_dict(sd, strict=True)
    return model.eval()
