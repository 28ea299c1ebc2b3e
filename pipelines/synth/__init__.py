"""Synthetic scenes with exact ground truth (`gomvs synth`).

- :mod:`.scene`: ``render_scene(out, kind, views, size, seed)``, the entry point, and the GT writers;
- :mod:`.geometry`: procedural object / street / room scenes (``make_scene``);
- :mod:`.cameras`: camera paths (``sample_cameras``);
- :mod:`.render`: the rasteriser with textures and lighting (``render_views``).
"""

from .cameras import sample_cameras
from .geometry import KINDS, Scene, make_scene
from .render import render_views
from .scene import gt_pairs, render_sample, render_scene, sample_surface, seen_surface

__all__ = ["KINDS", "Scene", "gt_pairs", "make_scene", "render_sample", "render_scene", "render_views",
           "sample_cameras", "sample_surface", "seen_surface"]
