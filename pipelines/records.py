"""What a stage wrote, file by file: size, mtime and a content digest, kept in its manifest.

A cache hit used to mean "the key matches and the output folders exist", so a truncated or deleted
``depth/00000003.pfm`` passed as cached. Now the manifest records every output file as
``"rel/path": [size, mtime_ns, sha1_16]`` and a hit checks them:

- cheap, on every hit: one ``stat`` per file. A missing file or another size is damage. Another
  mtime with the same size (a copied workspace, ``touch``) is settled by the content digest, so a
  ``cp -r`` of a workspace stays a cache hit.
- ``--verify``: the content digest of every file, whatever its stat says.

The digest is sha1 (a check against damage, not an adversary), 16 hex digits; files that are hard
links of one another (SfM's undistorted images and ``images/``) are read once.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

Record = list  # [size, mtime_ns, digest]


def digest(path: Path) -> str:
    h = hashlib.sha1()
    with open(path, "rb") as f:
        while block := f.read(1 << 20):
            h.update(block)
    return h.hexdigest()[:16]


def is_temporary(name: str) -> bool:
    """A half-written file of io.atomic_write_bytes / atomic_save (``.NAME.XXXX.tmp``,
    ``.STEM.tmpPID.EXT``), left behind when its writer was killed: never an output."""
    return name.startswith(".") and ".tmp" in name


def files_under(root: Path, rels) -> list[str]:
    """Every regular file in the outputs ``rels`` (files or folders relative to ``root``), sorted;
    temporaries of killed writers are left out."""
    out = []
    for rel in rels:
        p = root / rel
        if p.is_file():
            out.append(rel)
        elif p.is_dir():
            for dirpath, _, names in os.walk(p):
                for n in names:
                    if is_temporary(n):
                        continue
                    q = Path(dirpath, n)
                    if q.is_file() and not q.is_symlink():
                        out.append(q.relative_to(root).as_posix())
    return sorted(out)


def record_files(root: Path, rels: list[str], known: dict[str, Record] | None = None) -> dict[str, Record]:
    """Records for the files ``rels`` under ``root``. A file whose size and mtime match its entry in
    ``known`` keeps that digest (views carried over from an earlier run are not read again)."""
    known = known or {}
    by_inode: dict[tuple[int, int], str] = {}
    out: dict[str, Record] = {}
    for rel in rels:
        st = os.stat(root / rel)
        old = known.get(rel)
        if old and old[0] == st.st_size and old[1] == st.st_mtime_ns:
            out[rel] = [st.st_size, st.st_mtime_ns, old[2]]
            continue
        ino = (st.st_dev, st.st_ino)
        if ino not in by_inode:
            by_inode[ino] = digest(root / rel)
        out[rel] = [st.st_size, st.st_mtime_ns, by_inode[ino]]
    return out


def damaged(root: Path, records: dict[str, Record], verify: bool = False) -> dict[str, str]:
    """{rel: what is wrong} for the recorded files that are missing or changed (empty: all intact).

    Files whose mtime changed but content did not get their record's mtime refreshed in place
    (``records`` is updated), so the caller may save it and the next check is a stat again."""
    bad: dict[str, str] = {}
    for rel, (size, mtime, dig) in records.items():
        try:
            st = os.stat(root / rel)
        except OSError:
            bad[rel] = "missing"
            continue
        if st.st_size != size:
            bad[rel] = f"changed size ({st.st_size} bytes, was {size})"
        elif verify or st.st_mtime_ns != mtime:
            try:
                now = digest(root / rel)
            except OSError as e:
                bad[rel] = f"unreadable ({e.strerror})"
                continue
            if now != dig:
                bad[rel] = "content changed"
            else:
                records[rel] = [size, st.st_mtime_ns, dig]
    return bad


def _dumps(value, indent: int) -> str:
    """JSON with nested dicts indented and lists of plain values on one line (short to read)."""
    pad = "  " * indent
    if isinstance(value, dict) and value:
        items = [f"{pad}  {json.dumps(str(k))}: {_dumps(v, indent + 1)}" for k, v in value.items()]
        return "{\n" + ",\n".join(items) + f"\n{pad}}}"
    if isinstance(value, (list, tuple)) and any(isinstance(v, (dict, list, tuple)) for v in value):
        items = [f"{pad}  {_dumps(v, indent + 1)}" for v in value]
        return "[\n" + ",\n".join(items) + f"\n{pad}]"
    return json.dumps(value, default=str)


def dumps_manifest(manifest: dict) -> str:
    """A manifest as JSON: indented, lists on one line, one line per file in the ``files`` table."""
    files = manifest.get("files")
    body = {k: v for k, v in manifest.items() if k != "files"}
    text = _dumps(body, 0)
    if files is None:
        return text + "\n"
    rows = ",\n".join(f"    {json.dumps(k)}: {json.dumps(v)}" for k, v in files.items())
    table = "{\n" + rows + "\n  }" if rows else "{}"
    return text[:-2] + f',\n  "files": {table}\n}}\n'
