"""How per-view files are named, and how ids are read back from names and option strings."""

from __future__ import annotations

import re
from pathlib import Path


def view_name(view_id: int) -> str:
    """Zero-padded view id used for every per-view file in a workspace."""
    return f"{view_id:08d}"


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
