"""Depth stage (`gomvs depth`): per-view depth and confidence maps.

- :mod:`.stage`: the stage, ``run(ws, conf, force)``: samples per reference view, backends, outputs.
- :mod:`.gomvs_net`: the GoMVS network backend (official checkpoints load strict).
- :mod:`.classic`: the training-free backend (plane sweep + geometrically consistent propagation).

The interface a backend implements is in docs/depth_backends.md.
"""

from .stage import DepthConf, run

__all__ = ["DepthConf", "run"]
