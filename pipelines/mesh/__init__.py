"""Mesh stage (`gomvs mesh`): the fused cloud -> a trimmed, coloured surface (`WS/mesh.ply`).

- :mod:`.stage`: the stage, ``run(ws, conf, force)``, and ``MeshConf``;
- :mod:`.poisson`: the method as array functions (``surface``: scale, thin, screened Poisson, trim);
- :mod:`.render`: the ray-cast preview (``mesh_png``);
- :mod:`.metrics`: mesh and cloud against ground truth (benchmark and tests).
"""

from .stage import MeshConf, run

__all__ = ["MeshConf", "run"]
