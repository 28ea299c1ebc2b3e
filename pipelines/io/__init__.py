"""File formats shared by every stage (see shared/DESIGN.md, "Formats and conventions").

Conventions, fixed once here:
- cameras: OpenCV frame (x right, y down, z forward); ``extrinsic`` is world->camera 4x4;
  ``K`` is at the resolution of the image it sits beside; pixel (x, y) back-projects through
  K^-1 [x, y, 1] (integer pixel coordinates, no half-pixel shift).
- depth: z-depth, float32 PFM, 0 = no estimate; confidence: float32 PFM in [0, 1].
- normals: unit vectors [3, H, W] in the camera frame, facing the camera; on disk (n + 1) / 2.
- clouds: binary little-endian PLY, float32 xyz, uchar rgb, float32 normals where known.

One module per format; this package re-exports them, so ``from pipelines.io import X`` (and
``io.X`` at call time, which tests patch) stays the one way to reach them.
"""

from __future__ import annotations

from .atomic import UMASK, atomic_save, atomic_write_bytes, default_mode  # noqa: F401
from .cams import Camera, Pairs, check_intrinsic, format_cam, read_cam, read_pair, write_cam, write_pair  # noqa: F401
from .images import IMAGE_EXTS, is_truncated, list_images, read_image, write_image  # noqa: F401
from .maps import (  # noqa: F401
                   find_normal_file,
                   orient_to_camera,
                   pfm_is_complete,
                   pixel_rays,
                   read_confidence,
                   read_depth,
                   read_normal,
                   read_pfm,
                   write_normal,
                   write_pfm,
)
from .names import numeric_id, parse_id_list, view_name  # noqa: F401
from .ply import read_ply, write_ply  # noqa: F401
