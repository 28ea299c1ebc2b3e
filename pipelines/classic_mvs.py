"""Depth-stage backend "classic" (the no-weights default). The method lives in `pipelines.classic`;
this module is the name `pipelines.depth` dispatches to."""

from pipelines.classic import ClassicConf, estimate, make_backend, predict

__all__ = ["ClassicConf", "estimate", "make_backend", "predict"]
