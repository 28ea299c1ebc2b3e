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


def forget_file_records(ws: Path, stage: str) -> None:
    """Drop a stage manifest's file records, as in a workspace written before they existed: its
    outputs are then trusted as they stand, so a test can hand-edit them to exercise a reader's own
    checks (with the records, a hand-edited output is reported as damaged before any reader runs)."""
    import json

    p = Path(ws) / stage / "manifest.json"
    m = json.loads(p.read_text())
    m.pop("files", None)
    p.write_text(json.dumps(m))


MANIFEST_FIELDS = ("stage", "key", "options", "upstream", "outputs", "views", "view_keys", "layout")


def outputs_digest(ws: Path) -> str:
    """Hash of what a run produced, independent of when and how it ran: every file's bytes outside
    .staging (logs left out), and of each manifest the fields that describe the result, not the run
    (key, options, upstream, outputs, views, layout; not its times, resume counts or file mtimes)."""
    import json

    h = hashlib.sha1()
    for p in sorted(Path(ws).rglob("*")):
        if not p.is_file() or ".staging" in p.parts or p.suffix == ".log":
            continue
        h.update(str(p.relative_to(ws)).encode())
        if p.name == "manifest.json":
            m = json.loads(p.read_text())
            h.update(json.dumps({k: m.get(k) for k in MANIFEST_FIELDS}, sort_keys=True).encode())
        else:
            h.update(p.read_bytes())
    return h.hexdigest()
