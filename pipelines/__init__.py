"""gomvs pipelines: one module per stage (sfm, import, normals, depth, fuse, eval, train).

Each stage module exposes a single entry point ``run(ws, conf, force=False)``; the CLI in
``gomvs_cli`` only parses options and calls it. Shared formats live in :mod:`pipelines.io`,
the cache in :mod:`pipelines.workspace`.
"""

__version__ = "0.1.0"
