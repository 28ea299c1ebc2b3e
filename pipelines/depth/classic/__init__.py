"""Training-free depth: cascade plane sweep + ZNCC + geometrically consistent propagation.

`estimate` is the tensor-level method, `predict(sample)` / `make_backend(conf, device)` the
depth-stage interface (see mvs.py). Those load torch, so they are imported on first use: the depth
stage's cache key reads the resolved options (:mod:`.options`) and a cache hit must not load torch.
"""

from .options import ClassicConf

__all__ = ["ClassicConf", "estimate", "make_backend", "predict"]


def __getattr__(name: str):
    if name in ("estimate", "make_backend", "predict"):
        from . import mvs

        return getattr(mvs, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
