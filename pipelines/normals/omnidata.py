"""Omnidata DPT-Hybrid normals: checkpoint loading and the tile predictor (registry name "omnidata").

Where users get the file (it is never downloaded by gomvs; pass it with ``--weights``):
- ``omnidata_dpt_normal_v2.ckpt``, the checkpoint the GoMVS and MonoSDF authors used: from the
  Omnidata repository (EPFL-VILAB/omnidata, ``omnidata_tools/torch/tools/
  download_surface_normal_models.sh``) or its Zenodo record 10447888.
- The torch.hub mirror's bare state_dict (Hugging Face ``sashasax/omnidata_normal_dpt_hybrid_384``,
  used by alexsax/omnidata_models) loads the same way.

Loading follows Omnidata's demo: ``ckpt['state_dict']`` with the 6-character ``model.`` prefix
stripped, or a bare state_dict; then a strict load. Any other key set is rejected in one line.

Pre/post-processing (reference/omnidata.md): input RGB in [0,1] with no mean/std normalisation at
384x384; output clamped to [0,1], decoded n = 2c - 1 and L2-normalised. The decoded vectors are
already in the OpenCV camera frame (x right, y down, z into the scene) and face the camera.
"""

from __future__ import annotations

import pickle
import zipfile
from pathlib import Path

import torch
from torch import Tensor

from ..errors import GomvsError
from .models import NormalModel, fingerprint
from .omnidata_net import OmnidataDPTHybrid

TILE = 384
PREFIX = "model."
WEIGHTS_HELP = ("get omnidata_dpt_normal_v2.ckpt from the Omnidata repository (EPFL-VILAB/omnidata, "
                "tools/download_surface_normal_models.sh) or Zenodo record 10447888")


def build(out_channels: int = 3, device: str | torch.device = "cpu") -> OmnidataDPTHybrid:
    """The network with random weights (for tests and benchmarks); ``device="meta"`` allocates
    nothing (for checking keys, or before loading a checkpoint with ``assign=True``)."""
    with torch.device(device):
        return OmnidataDPTHybrid(out_channels)


def _read_checkpoint(path: Path, trust: bool = False) -> dict:
    """torch.load with weights_only=True (a checkpoint is data, not code). A Lightning checkpoint may
    also pickle training objects (hyper-parameters, callbacks); those need ``trust`` (full unpickling,
    only for a file from a source you trust)."""
    if not path.is_file():
        raise GomvsError(f"{path}: checkpoint not found; {WEIGHTS_HELP}")
    try:
        return torch.load(path, map_location="cpu", weights_only=not trust)
    except pickle.UnpicklingError as e:
        if not zipfile.is_zipfile(path):  # torch >= 1.6 files are zip archives; this is something else
            raise GomvsError(f"{path}: not a readable torch checkpoint (not a torch zip archive)") from None
        raise GomvsError(f"{path}: the checkpoint pickles objects other than tensors "
                         f"({str(e).splitlines()[0][:100]}); if you trust the file, rerun with "
                         "--trust-checkpoint") from None
    except Exception as e:  # truncated zip, not a torch file, ...
        raise GomvsError(f"{path}: not a readable torch checkpoint ({e.__class__.__name__}: "
                         f"{str(e).splitlines()[0][:120] if str(e) else 'no detail'})") from None


def extract_state_dict(ckpt: object, path: Path) -> dict[str, Tensor]:
    """Omnidata's rule: ``{k[6:]: v}`` of ``ckpt['state_dict']`` (the ``model.`` prefix), else ckpt."""
    if isinstance(ckpt, dict) and "state_dict" in ckpt and isinstance(ckpt["state_dict"], dict):
        sd = ckpt["state_dict"]
        return {k[len(PREFIX):] if k.startswith(PREFIX) else k: v for k, v in sd.items()}
    if isinstance(ckpt, dict) and all(isinstance(v, Tensor) for v in ckpt.values()) and ckpt:
        return dict(ckpt)
    raise GomvsError(f"{path}: not a model checkpoint (expected a state_dict or a dict with 'state_dict')")


def check_state_dict(sd: dict[str, Tensor], model: torch.nn.Module, path: Path) -> None:
    """Key set and shapes must be exactly the model's; else one line saying what differs."""
    want = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    missing = sorted(set(want) - set(sd))
    extra = sorted(set(sd) - set(want))
    wrong = sorted(k for k in set(want) & set(sd) if tuple(sd[k].shape) != want[k])
    if not (missing or extra or wrong):
        return
    hint = ""
    out = sd.get("scratch.output_conv.4.weight")
    if out is not None and tuple(out.shape)[:1] == (1,) and not missing:
        hint = " (it looks like the Omnidata *depth* model: 1 output channel)"
    parts = []
    if missing:
        parts.append(f"{len(missing)} of {len(want)} expected keys missing (e.g. {missing[0]})")
    if extra:
        parts.append(f"{len(extra)} unexpected keys (e.g. {extra[0]})")
    if wrong:
        k = wrong[0]
        parts.append(f"{len(wrong)} shape mismatches (e.g. {k}: {tuple(sd[k].shape)} vs {want[k]})")
    raise GomvsError(f"{path}: not an Omnidata DPT-Hybrid normal checkpoint{hint}: {'; '.join(parts)}; "
                     f"{WEIGHTS_HELP}")


def load_network(path: Path, trust: bool = False) -> OmnidataDPTHybrid:
    path = Path(path)
    sd = extract_state_dict(_read_checkpoint(path, trust), path)
    model = build(device="meta")  # no random init of 123 M parameters that are overwritten anyway
    check_state_dict(sd, model, path)
    model.load_state_dict({k: v.float() for k, v in sd.items()}, strict=True, assign=True)
    return model.eval()


def make_predictor(model: OmnidataDPTHybrid, device: torch.device, precision: str = "fp32"):
    """tiles [N,3,S,S] RGB in [0,1] -> unit normals [N,3,S,S], OpenCV camera frame (zero = none)."""
    dtype = {"fp32": torch.float32, "bf16": torch.bfloat16, "fp16": torch.float16}[precision]
    model = model.to(device)

    @torch.no_grad()
    def predict(tiles: Tensor) -> Tensor:
        x = tiles.to(device=device, dtype=torch.float32)
        with torch.autocast(device.type, dtype=dtype, enabled=dtype != torch.float32):
            c = model(x).float()
        n = c.clamp(0, 1) * 2 - 1
        norm = n.norm(dim=1, keepdim=True)
        # An all-zero (clamped) output decodes to (-1,-1,-1)/sqrt3: a real direction, kept as such.
        return (n / norm.clamp(min=1e-6)).to(tiles.device)

    return predict


def load(weights: Path | None, device: torch.device, precision: str = "fp32", trust: bool = False) -> NormalModel:
    """Registry loader: the checkpoint at ``weights`` as a :class:`NormalModel`."""
    if weights is None:
        raise GomvsError(f"the omnidata normal model needs --weights CKPT; {WEIGHTS_HELP}")
    weights = Path(weights)
    model = load_network(weights, trust)
    return NormalModel("omnidata", TILE, make_predictor(model, device, precision), fingerprint(weights),
                       size_multiple=32)
