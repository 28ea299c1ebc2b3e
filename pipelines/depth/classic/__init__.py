"""Training-free depth: cascade plane sweep + ZNCC + geometrically consistent propagation.

`estimate` is the tensor-level method, `predict(sample)` / `make_backend(conf, device)` the
depth-stage interface (see mvs.py)."""

from .mvs import ClassicConf, estimate, make_backend, predict

__all__ = ["ClassicConf", "estimate", "make_backend", "predict"]
