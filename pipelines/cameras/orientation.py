"""EXIF orientation: COLMAP must see photos upright, as viewers (and :func:`pipelines.io.read_image`) do.

A phone stores a portrait photo as landscape pixels plus an EXIF tag (274, Orientation) that tells
viewers to rotate it. OpenCV's decoder applies the tag; COLMAP's reader does not, so without this
SfM would calibrate sideways images while every later stage reads upright ones. Photos that carry a
rotation get an upright copy (Pillow's ``exif_transpose``, which keeps the other EXIF tags, so the
focal-length prior survives) in a folder beside symbolic links to the untouched others; COLMAP
reads that folder. The user's photos are never written.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

ORIENTATION_TAG = 0x0112


def exif_orientation(path: Path) -> int:
    """The EXIF orientation (1..8) of a JPEG/TIFF, 1 when absent or unreadable (PNGs rarely carry one)."""
    if Path(path).suffix.lower() not in (".jpg", ".jpeg", ".tif", ".tiff"):
        return 1
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:  # reads the header only
            value = im.getexif().get(ORIENTATION_TAG, 1)
    except (OSError, UnidentifiedImageError, SyntaxError, ValueError):
        return 1
    return value if isinstance(value, int) and 1 <= value <= 8 else 1


def upright_folder(photos: Path, names: list[str], rotated: list[str], out: Path) -> Path:
    """``out`` with upright copies of ``rotated`` and links to the other ``names`` in ``photos``."""
    from PIL import Image, ImageOps

    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    for name in names:
        src, dst = photos / name, out / name
        if name not in rotated:
            os.symlink(src.absolute(), dst)  # read-only use: COLMAP only reads through it
            continue
        with Image.open(src) as im:
            up = ImageOps.exif_transpose(im)  # rotates the pixels, drops the tag, keeps the rest
            up.save(dst, quality=95, exif=up.getexif(), subsampling=0)
    return out
