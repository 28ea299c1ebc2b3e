"""Cameras stage: poses, intrinsics, view pairs and depth ranges in the MVSNet layout.

Two entry points write the same outputs (``WS/sfm``, ``images``, ``cams``, ``pair.txt``):

- :mod:`.sfm`: ``run(ws, conf, force)`` for `gomvs sfm`: COLMAP (pycolmap) on a folder of photos,
  each COLMAP step in a child process (:mod:`.colmap_worker`);
- :mod:`.import_scene`: ``run(ws, conf, force)`` for `gomvs import`: a scene that already has
  cameras (MVSNet layout or a COLMAP model); depth maps made elsewhere beside them become the depth
  stage through :mod:`.import_depth`;
- :mod:`.view_selection`: source views and depth ranges from sparse points, shared by both.
"""
