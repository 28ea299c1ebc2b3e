"""COLMAP's dense-map file format (``stereo/depth_maps/*.bin``, ``stereo/normal_maps/*.bin``).

What COLMAP's ``Mat<float>::Write`` writes and its ``scripts/python/read_write_dense.py`` reads: a text
header ``width&height&channels&`` and then width * height * channels little-endian float32 values,
channel plane by channel plane, each plane row by row (numpy: ``reshape((width, height, channels),
order="F")`` then ``transpose(1, 0, 2)``). Depth maps have one channel (0 = no estimate), normal
maps three. pycolmap's ``DepthMap.read/write`` and ``NormalMap`` use the same bytes.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .errors import GomvsError
from .io import atomic_write_bytes

_MAX_HEADER = 64  # "width&height&channels&" with three integers


def read_colmap_array(path: Path) -> np.ndarray:
    """Read a COLMAP dense map: float32 [H, W] (one channel) or [H, W, C]; one-line errors."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise GomvsError(f"{path}: cannot read COLMAP map ({e.strerror})") from None
    fields, pos = [], 0
    for _ in range(3):
        end = data.find(b"&", pos, pos + _MAX_HEADER)
        if end < 0:
            raise GomvsError(f"{path}: not a COLMAP dense map (header 'width&height&channels&' expected)")
        fields.append(data[pos:end])
        pos = end + 1
    try:
        w, h, c = (int(f.decode("ascii")) for f in fields)
    except (UnicodeDecodeError, ValueError):
        raise GomvsError(f"{path}: not a COLMAP dense map (header {data[:pos]!r} is not 'width&height&channels&')"
                         ) from None
    if w <= 0 or h <= 0 or c <= 0:
        raise GomvsError(f"{path}: COLMAP map header gives an empty size {w}x{h}x{c}")
    body = data[pos:]
    if len(body) != 4 * w * h * c:
        raise GomvsError(f"{path}: truncated COLMAP map ({len(body) // 4} of {w * h * c} float32 values for "
                         f"{w}x{h}x{c}); re-export it")
    planes = np.frombuffer(body, dtype="<f4").reshape(c, h, w)
    arr = planes[0] if c == 1 else planes.transpose(1, 2, 0)
    return np.ascontiguousarray(arr, dtype=np.float32)


def write_colmap_array(path: Path, array: np.ndarray) -> None:
    """Write float32 [H, W] or [H, W, C] in COLMAP's dense-map format (atomically)."""
    a = np.asarray(array, dtype=np.float32)
    if a.ndim == 2:
        a = a[:, :, None]
    if a.ndim != 3:
        raise ValueError(f"a COLMAP map is [H,W] or [H,W,C], got {a.shape}")
    h, w, c = a.shape
    body = np.ascontiguousarray(a.transpose(2, 0, 1)).astype("<f4").tobytes()
    atomic_write_bytes(Path(path), f"{w}&{h}&{c}&".encode() + body)
