"""Fuse stage (`gomvs fuse`): depth maps -> one filtered, coloured point cloud (`WS/fused.ply`).

- :mod:`.stage`: the stage's entry point, ``run(ws, conf, force)``.
- :mod:`.options`: ``FuseConf``, the presets (``make_conf``) and the auto rules by depth method.
- :mod:`.stream`: the fusion loop, ``fuse(source, pairs, conf, sink)``, and ``fuse_arrays`` for in-memory views.
- :mod:`.filters`: the photometric, standard, dynamic and 3-D distance filters as tensor functions.
- :mod:`.views`: where views come from (workspace or arrays), the view cache, the streamed PLY sink.
"""

from .options import FuseConf, make_conf, resolve_auto
from .stage import run
from .stream import fuse, fuse_arrays

__all__ = ["FuseConf", "fuse", "fuse_arrays", "make_conf", "resolve_auto", "run"]
