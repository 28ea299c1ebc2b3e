"""The GoMVS network (Wu et al., CVPR 2024), compatible with the official checkpoints.

- :mod:`.gcp`: geometrically consistent propagation as plain tensor functions.
- :mod:`.layers`: FPN, PixelwiseNet, GoConv3D / GoUpConv3D, the GCA U-Net.
- :mod:`.model`: the cascade (hypotheses, warping, WTA).
- :mod:`.checkpoint`: strict loading of ``{"model": state_dict}`` files.
"""

from .checkpoint import load_gomvs, read_state_dict
from .model import GoMVS, stage_projections

__all__ = ["GoMVS", "load_gomvs", "read_state_dict", "stage_projections"]
