"""MVSNet ``cam.txt`` and ``pair.txt``: the camera and view-selection formats every stage reads."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import GomvsError
from .atomic import atomic_write_bytes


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
