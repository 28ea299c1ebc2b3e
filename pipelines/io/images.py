"""Photos: listing, reading (truncation-checked) and writing."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import GomvsError
from .atomic import atomic_write_bytes

IMAGE_EXTS = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp")


def list_images(folder: Path) -> list[Path]:
    folder = Path(folder)
    return sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTS)


def read_image(path: Path) -> np.ndarray:
    """Read an image as uint8 RGB [H, W, 3]; unreadable or truncated files raise :class:`GomvsError`."""
    import cv2  # here, not at module level: `gomvs --help` and cache hits never load OpenCV

    path = Path(path)
    data = np.fromfile(path, dtype=np.uint8) if path.exists() else None
    if data is None:
        raise GomvsError(f"{path}: image not found")
    try:  # decodes EXIF-rotated JPEGs upright, as viewers show them (sfm feeds COLMAP the same pixels)
        img = cv2.imdecode(data, cv2.IMREAD_COLOR) if data.size else None
    except cv2.error as e:  # e.g. a header claiming more pixels than OpenCV's limit
        msg = str(e).strip().splitlines()[-1] if str(e).strip() else "decoder error"
        raise GomvsError(f"{path}: not a readable image ({msg})") from None
    if img is None:
        raise GomvsError(f"{path}: not a readable image (corrupt, truncated or not an image)")
    if is_truncated(path, data):
        raise GomvsError(f"{path}: the image file is truncated")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def is_truncated(path: Path, data: np.ndarray) -> bool:
    """JPEG without its end-of-image marker, PNG without IEND: decoders may still return grey rows."""
    suffix = Path(path).suffix.lower()
    tail = data[-64:].tobytes()
    if suffix in (".jpg", ".jpeg"):
        return b"\xff\xd9" not in tail
    if suffix == ".png":
        return b"IEND" not in tail
    return False


def write_image(path: Path, rgb: np.ndarray) -> None:
    import cv2

    path = Path(path)
    bgr = cv2.cvtColor(np.asarray(rgb), cv2.COLOR_RGB2BGR) if np.asarray(rgb).ndim == 3 else rgb
    ok, buf = cv2.imencode(path.suffix, bgr)
    if not ok:
        raise GomvsError(f"{path}: cannot encode image")
    atomic_write_bytes(path, buf.tobytes())
