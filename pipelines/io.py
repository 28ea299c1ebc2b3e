"""File formats shared by every stage (see shared/DESIGN.md, "Formats and conventions").

Conventions, fixed once here:
- cameras: OpenCV frame (x right, y down, z forward); ``extrinsic`` is world->camera 4x4;
  ``K`` is at the resolution of the image it sits beside; pixel (x, y) back-projects through
  K^-1 [x, y, 1] (integer pixel coordinates, no half-pixel shift).
- depth: z-depth, float32 PFM, 0 = no estimate; confidence: float32 PFM in [0, 1].
- normals: unit vectors [3, H, W] in the camera frame, facing the camera; on disk (n + 1) / 2.
- clouds: binary little-endian PLY, float32 xyz, uchar rgb, float32 normals where known.
"""

from __future__ import annotations

import os
import re
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import GomvsError

IMAGE_EXTS = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp")


def view_name(view_id: int) -> str:
    """Zero-padded view id used for every per-view file in a workspace."""
    return f"{view_id:08d}"


# ----------------------------------------------------------------------------------------- atomic
def _read_umask() -> int:
    # Python has no getter: set and restore. Done once at import, before any worker thread exists,
    # because the umask is process-wide and a thread creating a file in between would get mode 0666.
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


UMASK = _read_umask()


def default_mode(directory: bool = False) -> int:
    """The mode open()/mkdir() would give a new file or folder under the process umask."""
    return (0o777 if directory else 0o666) & ~UMASK


def _named(e: OSError, path: Path) -> OSError:
    """A write error that says which file (a failed write() carries no file name)."""
    return OSError(e.errno, e.strerror or str(e), str(path))


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write through a temp file in the same folder and rename, so readers never see half a file.

    The data is fsynced before the rename: on shared storage (NFS) another node that sees the new
    name must also see all of its bytes, and after a crash a name never points at a hole.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, default_mode())  # mkstemp makes 0600; the result should look like any written file
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as e:
        Path(tmp).unlink(missing_ok=True)
        if e.filename:
            raise
        raise _named(e, path) from e
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_save(path: Path, writer) -> None:
    """Call ``writer(tmp_path)`` and rename the result onto ``path`` (keeps ``path``'s suffix)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp{os.getpid()}{path.suffix}")
    try:
        writer(tmp)
        fd = os.open(tmp, os.O_RDONLY)  # durable before it gets its name (see atomic_write_bytes)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        if e.filename:
            raise
        raise _named(e, path) from e
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


# ----------------------------------------------------------------------------------------- cameras
@dataclass
class Camera:
    """One MVSNet ``cam.txt``: extrinsic (world->camera 4x4), K (3x3), and the depth line."""

    extrinsic: np.ndarray
    K: np.ndarray
    depth_min: float
    depth_interval: float
    depth_num: int | None = None
    depth_max: float | None = None

    @property
    def R(self) -> np.ndarray:
        return self.extrinsic[:3, :3]

    @property
    def t(self) -> np.ndarray:
        return self.extrinsic[:3, 3]

    @property
    def center(self) -> np.ndarray:
        """Camera centre in world coordinates."""
        return -self.R.T @ self.t

    def scaled(self, sx: float, sy: float | None = None) -> "Camera":
        """The same camera for an image resized by (sx, sy) (integer-pixel convention)."""
        sy = sx if sy is None else sy
        K = self.K.copy()
        K[0, :] *= sx
        K[1, :] *= sy
        return Camera(self.extrinsic.copy(), K, self.depth_min, self.depth_interval, self.depth_num, self.depth_max)

    def depth_range(self) -> tuple[float, float]:
        """(min, max) depth: line 11's max when given, else min + 192 intervals (MVSNet default)."""
        if self.depth_max is not None:
            return self.depth_min, self.depth_max
        n = self.depth_num if self.depth_num else 192
        return self.depth_min, self.depth_min + self.depth_interval * n


def _parse_rows(lines: list[str], start: int, n_rows: int, n_cols: int, path: Path, what: str) -> np.ndarray:
    try:
        rows = [[float(v) for v in lines[start + i].split()] for i in range(n_rows)]
        arr = np.array(rows, dtype=np.float64)
    except (IndexError, ValueError):
        raise GomvsError(f"{path}: malformed cam file, cannot read the {what} matrix; expected "
                         f"'{what}' and {n_rows} rows of {n_cols} numbers (MVSNet cam.txt layout)") from None
    if arr.shape != (n_rows, n_cols):
        raise GomvsError(f"{path}: malformed cam file, the {what} matrix must be {n_rows}x{n_cols}, got rows of "
                         f"{[len(r) for r in rows]} numbers")
    return arr


def read_cam(path: Path) -> Camera:
    """Read an MVSNet ``cam.txt``; every failure is a one-line :class:`GomvsError` naming the file."""
    path = Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise GomvsError(f"{path}: cannot read cam file ({e.__class__.__name__})") from None
    lines = [ln.strip() for ln in text.splitlines()]
    words = [ln.lower() for ln in lines]
    if "extrinsic" not in words or "intrinsic" not in words:
        raise GomvsError(f"{path}: malformed cam file, missing the 'extrinsic' or 'intrinsic' header line")
    e0, k0 = words.index("extrinsic"), words.index("intrinsic")
    extrinsic = _parse_rows(lines, e0 + 1, 4, 4, path, "extrinsic")
    K = _parse_rows(lines, k0 + 1, 3, 3, path, "intrinsic")
    rest = [ln for ln in lines[k0 + 4:] if ln]
    depth = [0.0, 0.0]
    if rest:
        try:
            depth = [float(v) for v in rest[0].split()]
        except ValueError:
            raise GomvsError(f"{path}: malformed depth line '{rest[0]}'; expected "
                             "'depth_min depth_interval [depth_num depth_max]'") from None
        if len(depth) < 2:
            raise GomvsError(f"{path}: depth line needs at least 'depth_min depth_interval'")
    if not (np.isfinite(extrinsic).all() and np.isfinite(K).all() and np.isfinite(depth).all()):
        raise GomvsError(f"{path}: the cam file contains NaN or inf; regenerate it (gomvs sfm or gomvs import)")
    check_intrinsic(K, path)
    # An all-zero line means "no range known" (the stages that need one say so); otherwise both > 0.
    if rest and any(depth) and not (depth[0] > 0 and depth[1] > 0):
        raise GomvsError(f"{path}: depth line '{rest[0]}' needs depth_min > 0 and depth_interval > 0 (or all "
                         "zeros for no range); regenerate the cam file (gomvs sfm or gomvs import) or fix its line 11")
    R = extrinsic[:3, :3]
    with np.errstate(all="ignore"):  # 1e300 entries overflow here; the check still fails as it should
        rotation = np.allclose(R @ R.T, np.eye(3), atol=1e-3)
    if not rotation:
        raise GomvsError(f"{path}: the extrinsic's 3x3 block is not a rotation (world->camera expected)")
    cam = Camera(extrinsic, K, depth[0], depth[1])
    if len(depth) >= 3:
        cam.depth_num = int(round(depth[2]))
    if len(depth) >= 4:
        cam.depth_max = depth[3]
    return cam


def _num(v: float) -> str:
    """Shortest text that reads back as the same float64 (repr): a cam file written from a read one
    keeps its numbers exactly (the depth list is built from them, so an ulp matters)."""
    return repr(float(v))


def check_intrinsic(K: np.ndarray, path: Path) -> None:
    """A pinhole K: [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0 and a skew far below fx."""
    fx, fy = K[0, 0], K[1, 1]
    if not (np.allclose(K[2], [0, 0, 1], atol=1e-6) and abs(K[1, 0]) < 1e-6):
        raise GomvsError(f"{path}: the intrinsic is not a camera matrix (rows 2-3 must be '0 fy cy' and "
                         f"'0 0 1', got {K[1].tolist()} and {K[2].tolist()})")
    if not (fx > 1e-9 and fy > 1e-9):
        raise GomvsError(f"{path}: the intrinsic's focal length must be positive (fx {fx:g}, fy {fy:g})")
    if abs(K[0, 1]) > 0.05 * fx or not (1e-3 < fx / fy < 1e3):
        raise GomvsError(f"{path}: implausible intrinsic (skew {K[0, 1]:g}, fx {fx:g}, fy {fy:g}); "
                         "check that the matrix is K in pixels")


def format_cam(cam: Camera) -> str:
    lines = ["extrinsic"]
    lines += [" ".join(_num(v) for v in row) for row in cam.extrinsic]
    lines += ["", "intrinsic"]
    lines += [" ".join(_num(v) for v in row) for row in cam.K]
    depth = [_num(cam.depth_min), _num(cam.depth_interval)]
    if cam.depth_num is not None or cam.depth_max is not None:
        n = cam.depth_num if cam.depth_num is not None else 192
        dmax = cam.depth_max if cam.depth_max is not None else cam.depth_min + cam.depth_interval * n
        depth += [str(int(n)), _num(dmax)]
    lines += ["", " ".join(depth), ""]
    return "\n".join(lines)


def write_cam(path: Path, cam: Camera) -> None:
    atomic_write_bytes(Path(path), format_cam(cam).encode())


# ----------------------------------------------------------------------------------------- pairs
Pairs = dict[int, list[tuple[int, float]]]


def read_pair(path: Path) -> Pairs:
    """Read ``pair.txt`` into {ref_id: [(src_id, score), ...]} in file order."""
    path = Path(path)
    try:
        tokens = path.read_text().split()
    except (OSError, UnicodeDecodeError) as e:
        raise GomvsError(f"{path}: cannot read pair file ({e.__class__.__name__})") from None
    pairs: Pairs = {}
    pos = 0

    def take(kind):
        nonlocal pos
        if pos >= len(tokens):
            raise GomvsError(f"{path}: malformed pair file, it ends early (after {len(pairs)} views); expected N "
                             "then per view 'id' and 'n id score id score ...'")
        tok = tokens[pos]
        pos += 1
        try:
            v = kind(tok)
        except ValueError:
            raise GomvsError(f"{path}: malformed pair file, '{tok}' is not a number (token {pos})") from None
        if kind is float and not np.isfinite(v):
            raise GomvsError(f"{path}: malformed pair file, score '{tok}' is not finite")
        return v

    n = take(int)
    if n < 0:
        raise GomvsError(f"{path}: malformed pair file, negative view count {n}")
    for _ in range(n):
        ref = take(int)
        m = take(int)
        if m < 0:
            raise GomvsError(f"{path}: malformed pair file, view {ref} has a negative source count")
        pairs[ref] = [(take(int), take(float)) for _ in range(m)]
        if any(s == ref for s, _ in pairs[ref]):
            raise GomvsError(f"{path}: malformed pair file, view {ref} is listed as its own source; "
                             "regenerate it (gomvs sfm or gomvs import --recompute-pairs)")
    if pos != len(tokens):
        raise GomvsError(f"{path}: malformed pair file, {len(tokens) - pos} extra tokens after {n} views")
    return pairs


def write_pair(path: Path, pairs: Pairs) -> None:
    lines = [str(len(pairs))]
    for ref, srcs in pairs.items():
        lines.append(str(ref))
        lines.append(" ".join([str(len(srcs))] + [f"{s} {score:.6g}" for s, score in srcs]))
    atomic_write_bytes(Path(path), ("\n".join(lines) + "\n").encode())


# ----------------------------------------------------------------------------------------- PFM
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


# ----------------------------------------------------------------------------------------- images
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


# ----------------------------------------------------------------------------------------- PLY
def write_ply(path: Path, xyz: np.ndarray, rgb: np.ndarray | None = None, normals: np.ndarray | None = None,
              extra: dict[str, np.ndarray] | None = None) -> None:
    """Binary little-endian PLY: float32 x y z, uchar red green blue, float32 nx ny nz, then extras."""
    from plyfile import PlyData, PlyElement

    xyz = np.asarray(xyz)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    cols = [xyz[:, 0], xyz[:, 1], xyz[:, 2]]
    if rgb is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
        rgb = np.clip(np.asarray(rgb), 0, 255).astype(np.uint8)
        cols += [rgb[:, 0], rgb[:, 1], rgb[:, 2]]
    if normals is not None:
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
        cols += [normals[:, 0], normals[:, 1], normals[:, 2]]
    for name, values in (extra or {}).items():
        values = np.asarray(values)
        fields.append((name, "<f4" if values.dtype.kind == "f" else "<i4"))
        cols.append(values)
    vertex = np.empty(len(xyz), dtype=fields)
    for (name, _), col in zip(fields, cols):
        vertex[name] = col
    atomic_save(Path(path), lambda p: PlyData([PlyElement.describe(vertex, "vertex")], byte_order="<").write(str(p)))


def read_ply(path: Path) -> dict[str, np.ndarray]:
    """Read a PLY (ascii or binary, float or double coordinates) into a dict.

    Keys: ``xyz`` float64 [N,3]; ``rgb`` uint8 [N,3] and ``normals`` float32 [N,3] when present;
    ``faces`` int64 [M,3] when the file has triangles; every other vertex property by name.
    """
    from plyfile import PlyData

    path = Path(path)
    if not path.exists():
        raise GomvsError(f"{path}: point cloud not found")
    try:
        ply = PlyData.read(str(path))
        v = ply["vertex"].data
    except Exception as e:  # plyfile raises several types on malformed files
        raise GomvsError(f"{path}: not a readable PLY file ({e})") from None
    names = v.dtype.names or ()
    missing = [c for c in "xyz" if c not in names]
    if missing:
        raise GomvsError(f"{path}: the PLY's vertices have no {', '.join(missing)} property; a point cloud needs "
                         "'property float x', 'y' and 'z'")
    try:
        out = {"xyz": np.stack([v["x"], v["y"], v["z"]], 1).astype(np.float64)}
    except (TypeError, ValueError) as e:  # list-typed coordinates
        raise GomvsError(f"{path}: unreadable vertex coordinates ({e})") from None
    if {"red", "green", "blue"} <= set(names):
        out["rgb"] = np.stack([v["red"], v["green"], v["blue"]], 1).astype(np.uint8)
    if {"nx", "ny", "nz"} <= set(names):
        out["normals"] = np.stack([v["nx"], v["ny"], v["nz"]], 1).astype(np.float32)
    for n in names:
        if n not in ("x", "y", "z", "red", "green", "blue", "nx", "ny", "nz"):
            out[n] = np.asarray(v[n])
    if "face" in ply and ply["face"].count > 0:
        key = "vertex_indices" if "vertex_indices" in ply["face"].data.dtype.names else ply["face"].data.dtype.names[0]
        faces = ply["face"].data[key]
        tri = [f for f in faces if len(f) >= 3]
        if tri:
            out["faces"] = np.array([f[:3] for f in tri], dtype=np.int64)
    return out


def parse_id_list(spec: str) -> list[int]:
    """'0,3,5-8' -> [0, 3, 5, 6, 7, 8]; raises ValueError on anything else (callers word the error)."""
    ids: list[int] = []
    for part in spec.split(","):
        if "-" in part:
            a, b = part.split("-")
            ids.extend(range(int(a), int(b) + 1))
        elif part.strip():
            ids.append(int(part))
    return ids


_ID_RE = re.compile(r"(\d+)")


def numeric_id(name: str) -> int | None:
    """The first run of digits in a file stem ('00000012_cam' -> 12), or None."""
    found = _ID_RE.findall(Path(name).stem)
    return int(found[0]) if found else None
