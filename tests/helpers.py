"""Helpers shared by test modules (importable: pytest puts tests/ on sys.path)."""

import hashlib
from pathlib import Path


def ws_digest(ws: Path) -> str:
    """Hash of every file in the workspace outside .staging (what 'untouched' must preserve)."""
    h = hashlib.sha1()
    for p in sorted(Path(ws).rglob("*")):
        if p.is_file() and ".staging" not in p.parts:
            h.update(str(p.relative_to(ws)).encode() + p.read_bytes())
    return h.hexdigest()
