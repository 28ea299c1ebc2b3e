"""Fuse stage (`gomvs fuse`): depth maps -> one filtered, coloured point cloud (`WS/fused.ply`).

- :mod:`.stage`: the stage, ``run(ws, conf, force)``, presets (``make_conf``) and ``fuse_arrays``.
- :mod:`.filters`: the photometric, standard, dynamic and 3-D distance filters as tensor functions.
- :mod:`.views`: where views come from (workspace or arrays), the view cache, the streamed PLY sink.
"""

from .stage import FuseConf, fuse, fuse_arrays, make_conf, run

__all__ = ["FuseConf", "fuse", "fuse_arrays", "make_conf", "run"]
