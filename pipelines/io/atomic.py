"""Atomic, fsynced writes with the mode a plain open() would give (see shared/DESIGN.md)."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path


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
