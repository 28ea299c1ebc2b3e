"""One writer per workspace: an OS file lock held for the whole of a command that writes into it.

Two `gomvs depth` (or `fuse --force`, or any two stages) on one workspace would otherwise swap
their outputs into the same folders and leave a manifest that describes neither. The lock is
``WS/.staging/lock``, taken with the ``filelock`` library (``flock`` on POSIX), so the operating
system releases it when the holder exits in any way, SIGKILL included: no stale lock to clean up.
Beside it ``WS/.staging/lock.json`` names the holder (pid, command line, start time), so the second
command stops at once with one line saying who holds the workspace (or waits ``GOMVS_LOCK_WAIT``
seconds for it first, for scripts that queue work on purpose).

Scopes nest within one process (``gomvs reconstruct`` holds it and each stage it calls re-enters),
keyed by the workspace's absolute path. Worker processes that write views into a stage's staging
folder for a parent that holds the lock must not take it themselves: the parent holds it for them.

When the workspace folder does not exist yet, the lock is taken when the first stage creates it
(``Workspace.ensure_writable``), so a command that fails on bad input before any work leaves no
empty workspace behind.
"""

from __future__ import annotations

import json
import os
import shlex
import sys
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from filelock import FileLock, Timeout

from .errors import GomvsError

LOCK_NAME = "lock"  # inside WS/.staging (outside what ws_digest and the stages look at)


@dataclass
class _Scope:
    depth: int = 0
    lock: FileLock | None = None
    info: Path | None = None
    what: str = ""


_SCOPES: dict[str, _Scope] = {}  # absolute workspace path -> this process's hold on it


def command_line() -> str:
    """The holder's command as a user typed it (``gomvs depth -w ws``)."""
    argv = list(sys.argv) or ["python"]
    name = Path(argv[0]).name
    if name in ("main.py", "__main__.py"):
        name = "gomvs"
    return shlex.join([name, *argv[1:]])


def _wait_seconds() -> float:
    try:
        return max(0.0, float(os.environ.get("GOMVS_LOCK_WAIT", "0")))
    except ValueError:
        return 0.0


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _holder(info: Path) -> str:
    """Who holds the lock. The holder writes its record right after acquiring, so a missing record,
    or one left by a killed holder (dead pid), is read again for up to a second."""
    for _ in range(20):
        try:
            h = json.loads(info.read_text())
            if _alive(int(h["pid"])):
                return f"`{h['command']}` (pid {h['pid']}, since {h['started']})"
        except (OSError, ValueError, KeyError, TypeError):
            pass
        time.sleep(0.05)
    return "another gomvs command"


def _acquire(root: Path, scope: _Scope) -> None:
    staging = root / ".staging"
    staging.mkdir(parents=True, exist_ok=True)
    lock = FileLock(staging / LOCK_NAME)
    wait = _wait_seconds()
    try:
        lock.acquire(timeout=wait, poll_interval=0.2)
    except Timeout:
        waited = f" (waited {wait:g} s)" if wait else ""
        raise GomvsError(f"{root}: this workspace is in use by {_holder(staging / (LOCK_NAME + '.json'))}{waited}; "
                         "wait for it to finish (or set GOMVS_LOCK_WAIT=SECONDS to queue), "
                         "or give this command another -w folder") from None
    info = staging / f"{LOCK_NAME}.json"
    record = {"pid": os.getpid(), "command": command_line(), "doing": scope.what,
              "started": time.strftime("%Y-%m-%d %H:%M:%S")}
    tmp = staging / f".{LOCK_NAME}.{os.getpid()}.json"
    tmp.write_text(json.dumps(record) + "\n")
    os.replace(tmp, info)
    scope.lock, scope.info = lock, info


def held(root: Path) -> bool:
    """Whether this process holds the workspace's lock."""
    s = _SCOPES.get(str(Path(root).absolute()))
    return bool(s and s.lock is not None)


def ensure_held(root: Path) -> None:
    """Take the lock of a scope opened before its workspace folder existed (no-op otherwise)."""
    s = _SCOPES.get(str(Path(root).absolute()))
    if s is not None and s.depth > 0 and s.lock is None:
        _acquire(Path(root).absolute(), s)


@contextmanager
def workspace_lock(root: Path | str, what: str = ""):
    """Hold ``root``'s lock for the block (re-entrant in one process; see the module docstring)."""
    root = Path(root).expanduser().absolute()
    key = str(root)
    scope = _SCOPES.setdefault(key, _Scope(what=what))
    outer = scope.depth == 0
    scope.depth += 1
    try:
        if outer and scope.lock is None and root.is_dir():
            _acquire(root, scope)
        yield
    finally:
        scope.depth -= 1
        if scope.depth == 0:
            _SCOPES.pop(key, None)
            if scope.lock is not None:
                try:
                    if scope.info is not None:
                        scope.info.unlink(missing_ok=True)
                except OSError:
                    pass
                scope.lock.release()
