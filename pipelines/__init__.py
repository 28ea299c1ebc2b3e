"""gomvs pipelines: one package per stage, in chain order (cameras, normals, depth, fusion, evaluate),
plus synth and train.

Each stage exposes one entry point ``run(ws, conf, force=False) -> StageResult``; the CLI in
``gomvs_cli`` only parses options and calls it. Shared formats live in :mod:`pipelines.io`,
the cache in :mod:`pipelines.workspace`.
"""

__version__ = "0.1.0"
