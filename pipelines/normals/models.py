"""Monocular normal models: a small interface and a registry (name -> loader).

A model is whatever a loader returns: a :class:`NormalModel` holding a *predictor* for square tiles
(``[N,3,S,S]`` RGB in [0,1] -> ``[N,3,S,S]`` normals in the OpenCV camera frame: x right, y down,
z forward; need not be unit, zero = no prediction) and its tile size S. Tiling, merging,
orientation and the workspace are the stage's business, not the model's.

Adding a model (DSINE, Marigold-normals, StableNormal, ...) is one file plus one line here:

1. ``pipelines/normals/dsine.py`` with ``def load(weights: Path | None, device: torch.device,
   precision: str, trust: bool) -> NormalModel``: build the network, load the local checkpoint (never download;
   a missing or wrong file -> one-line GomvsError), and wrap it in a predictor that does the model's
   own input normalisation and converts its output to the OpenCV camera frame.
2. ``MODELS["dsine"] = "pipelines.normals.dsine:load"`` below.

``gomvs normals --from mono --model dsine --weights FILE`` then works, with tiling and caching.
"""

from __future__ import annotations

import hashlib
import importlib
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Callable

from ..errors import GomvsError

if TYPE_CHECKING:  # torch is imported by the model loaders, not by the registry (`gomvs --help`)
    import torch
    from torch import Tensor

# name -> "module:function"; imported only when chosen, so heavy models cost nothing until used.
MODELS: dict[str, str] = {
    "omnidata": "pipelines.normals.omnidata:load",
}


@dataclass
class NormalModel:
    name: str
    tile_size: int
    """Square input size S the model was trained at (tiles are cut at this size)."""
    predict: Callable[[Tensor], Tensor]
    """[N,3,S,S] RGB in [0,1] on any device -> [N,3,S,S] normals, OpenCV camera frame."""
    fingerprint: str
    """Identifies the weights for the cache key (e.g. file size + a hash of its head)."""
    size_multiple: int = 1
    """Tile sizes the network accepts must be multiples of this."""


def load_model(name: str, weights: Path | None, device: torch.device, precision: str = "fp32",
               trust: bool = False) -> NormalModel:
    """Look ``name`` up in :data:`MODELS` and call its loader (``trust``: allow full unpickling)."""
    if name not in MODELS:
        raise GomvsError(f"unknown normal model '{name}'; choose one of: {', '.join(sorted(MODELS))}")
    module, func = MODELS[name].split(":")
    return getattr(importlib.import_module(module), func)(weights, device, precision, trust)


def fingerprint(path: Path) -> str:
    """Size plus sha256 of the first and last MiB: cheap for a 1.4 GB file, changes with the weights."""
    size = path.stat().st_size
    h = hashlib.sha256(str(size).encode())
    with open(path, "rb") as f:
        h.update(f.read(1 << 20))
        if size > 2 << 20:
            f.seek(-(1 << 20), 2)
            h.update(f.read(1 << 20))
    return f"{size}-{h.hexdigest()[:16]}"
