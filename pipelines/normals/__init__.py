"""Normals stage: per-view surface normals (tiled monocular model, or the closed form from depth).

- ``from_depth.normals_from_depth``: closed-form normals from a depth map (torch, batched).
- ``tiling.predict_tiled``: any-size inference with a square-input model (tiles + rotation alignment).
- ``models``: registry of monocular normal models (name -> loader); ``omnidata`` is built in.
- ``stage.run(ws, conf, force)``: the ``gomvs normals`` stage.

Heavy pieces (the network, timm) are imported lazily, so depth code can import this package cheaply.
"""

__all__ = ["normals_from_depth", "valid_depth_mask", "run", "NormalsConf"]


def __getattr__(name):  # lazy: from_depth pulls in torch, the stage the workspace and log modules
    if name in ("normals_from_depth", "valid_depth_mask"):
        from . import from_depth
        return getattr(from_depth, name)
    if name in ("run", "NormalsConf"):
        from . import stage
        return getattr(stage, name)
    raise AttributeError(name)
