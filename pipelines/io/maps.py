"""Per-pixel maps: depth and confidence (float32 PFM) and normals ((n + 1) / 2 PNG), with the camera-ray helpers."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..errors import GomvsError
from .atomic import atomic_save, atomic_write_bytes
from .names import view_name


def read_pfm(path: Path) -> np.ndarray:
    """Read a PFM as float32 [H, W] (or [H, W, 3]) with row 0 at the top of the image."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            header = f.readline().decode("latin-1").strip()
            if header not in ("Pf", "PF"):
                raise ValueError("not a PFM header")
            dims = f.readline().decode("latin-1")
            while dims.startswith("#"):
                dims = f.readline().decode("latin-1")
            w, h = (int(v) for v in dims.split())
            if w <= 0 or h <= 0:
                raise ValueError(f"dimensions {w} x {h}")
            scale = float(f.readline().decode("latin-1").strip())
            if not np.isfinite(scale) or scale == 0:
                raise ValueError(f"scale {scale}")
            data = np.fromfile(f, dtype="<f4" if scale < 0 else ">f4")
    except (OSError, ValueError, UnicodeDecodeError) as e:
        raise GomvsError(f"{path}: not a readable PFM file ({e})") from None
    ch = 3 if header == "PF" else 1
    if data.size != w * h * ch:
        raise GomvsError(f"{path}: truncated PFM ({data.size} of {w * h * ch} values)")
    shape = (h, w, 3) if ch == 3 else (h, w)
    # PFM stores rows bottom-to-top.
    return np.ascontiguousarray(np.flipud(data.reshape(shape))).astype(np.float32)


def pfm_is_complete(path: Path) -> bool:
    """True when ``path`` is a PFM whose size matches its header (cheap: reads the header only)."""
    try:
        with open(path, "rb") as f:
            header = f.readline().strip()
            dims = f.readline()
            while dims.startswith(b"#"):
                dims = f.readline()
            w, h = (int(v) for v in dims.split())
            f.readline()  # scale
            body = os.fstat(f.fileno()).st_size - f.tell()
    except (OSError, ValueError):
        return False
    ch = {b"Pf": 1, b"PF": 3}.get(header)
    return ch is not None and body == w * h * ch * 4


def read_depth(path: Path) -> np.ndarray:
    """A depth map [H, W]: finite and >= 0 everywhere (0 = no estimate), else one line naming the file."""
    d = read_pfm(path)
    if d.ndim != 2:
        raise GomvsError(f"{path}: a depth map must have one channel, got {d.shape}")
    bad = ~np.isfinite(d) | (d < 0)
    if bad.any():
        raise GomvsError(f"{path}: {int(bad.sum())} depth values are NaN, inf or negative (0 means no estimate); "
                         "recompute it (gomvs depth --force)")
    return d


def read_confidence(path: Path) -> np.ndarray:
    """A confidence map [H, W] with values in [0, 1], else one line naming the file."""
    c = read_pfm(path)
    if c.ndim != 2:
        raise GomvsError(f"{path}: a confidence map must have one channel, got {c.shape}")
    if not (np.isfinite(c).all() and c.min(initial=0) >= 0 and c.max(initial=0) <= 1 + 1e-6):
        raise GomvsError(f"{path}: confidence values must lie in [0, 1] (found {np.nanmin(c):g} .. {np.nanmax(c):g} "
                         "or NaN); recompute it (gomvs depth --force)")
    return c


def write_pfm(path: Path, image: np.ndarray) -> None:
    """Write float32 PFM (little endian, rows bottom-to-top, as MVSNet/GoMVS write it)."""
    image = np.asarray(image, dtype=np.float32)
    if image.ndim == 3 and image.shape[2] == 3:
        header = "PF"
    elif image.ndim == 2:
        header = "Pf"
    else:
        raise ValueError(f"PFM needs [H,W] or [H,W,3], got {image.shape}")
    h, w = image.shape[:2]
    body = np.flipud(image).astype("<f4").tobytes()
    atomic_write_bytes(Path(path), f"{header}\n{w} {h}\n-1\n".encode() + body)


# ----------------------------------------------------------------------------------------- normals
def read_normal(path: Path, unit: bool = True) -> np.ndarray:
    """Read a GoMVS normal map: ``.npy`` [3, H, W] holding (n + 1) / 2; returns n, float32 [3, H, W].

    Also accepts [H, W, 3] arrays. Decoded as the release's loader does, ``(npy - 0.5) * 2`` in the
    file's own float type (so a float64 map gives n exactly), then float32. ``unit`` renormalises
    and returns (near) zero vectors as zero (invalid); ``unit=False`` is the release's decode as it
    is (the network path: GCP's depth ratio does not depend on |n|, but its rounding does).
    """
    path = Path(path)
    try:
        arr = np.load(path, allow_pickle=False)
    except Exception as e:  # numpy parses the header with tokenize/ast: many error types on garbage
        raise GomvsError(f"{path}: not a readable normal map (.npy expected: {e.__class__.__name__})") from None
    if not isinstance(arr, np.ndarray) or arr.dtype.kind not in "fiu":
        raise GomvsError(f"{path}: a normal map must be a numeric .npy array")
    if arr.ndim == 3 and arr.shape[0] != 3 and arr.shape[2] == 3:
        arr = arr.transpose(2, 0, 1)
    if arr.ndim != 3 or arr.shape[0] != 3:
        raise GomvsError(f"{path}: normal map must be [3,H,W] (or [H,W,3]), got shape {arr.shape}")
    if arr.dtype.kind != "f":
        arr = arr.astype(np.float32)
    n = ((arr - 0.5) * 2.0).astype(np.float32)
    if not unit:
        return np.ascontiguousarray(n)
    norm = np.linalg.norm(n, axis=0, keepdims=True)
    valid = norm > 0.3
    return np.where(valid, n / np.maximum(norm, 1e-8), 0.0).astype(np.float32)


def write_normal(path: Path, normal: np.ndarray) -> None:
    """Write unit normals [3, H, W] as (n + 1) / 2 float32 (zero vectors are stored as 0.5 = invalid)."""
    normal = np.asarray(normal, dtype=np.float32)
    if normal.ndim != 3 or normal.shape[0] != 3:
        raise ValueError(f"normal map must be [3,H,W], got {normal.shape}")
    atomic_save(Path(path), lambda p: np.save(p, (normal + 1.0) * 0.5))


def find_normal_file(folder: Path, view_id: int) -> Path | None:
    """Our name ``XXXXXXXX.npy`` or the authors' released name ``NNNNNN_normal.npy``."""
    for name in (f"{view_name(view_id)}.npy", f"{view_id:06d}_normal.npy"):
        p = Path(folder) / name
        if p.exists():
            return p
    return None


def orient_to_camera(normal: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Flip normals [3, H, W] that point away from the camera (n . ray > 0)."""
    _, h, w = normal.shape
    ray = pixel_rays(K, h, w)
    flip = (normal * ray).sum(0, keepdims=True) > 0
    return np.where(flip, -normal, normal)


def pixel_rays(K: np.ndarray, h: int, w: int) -> np.ndarray:
    """K^-1 [x, y, 1] for every integer pixel: [3, H, W] float32 (z = 1)."""
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    Kinv = np.linalg.inv(K)
    pix = np.stack([x, y, np.ones_like(x)], 0).reshape(3, -1)
    return (Kinv @ pix).reshape(3, h, w).astype(np.float32)
