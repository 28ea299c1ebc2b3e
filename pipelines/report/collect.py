"""What the report shows, gathered from the workspace's manifests and files only (no stage code,
no torch): cheap enough to run after every command."""

from __future__ import annotations

import json
import time
from pathlib import Path

from ..io import numeric_id, view_name
from ..workspace import STAGE_ORDER, Workspace

HISTORY = "history.jsonl"  # WS/history.jsonl: one line per successful gomvs command in this workspace
# What each stage reads, for the "stale" test (its manifest's upstream key differs from the current one).
READS = {"normals": ("sfm",), "depth": ("sfm", "normals"), "fuse": ("sfm", "depth", "normals"),
         "mesh": ("fuse",)}


def record_command(ws: Path, argv: list[str], started: float, seconds: float) -> None:
    """Append one command to WS/history.jsonl (the report's 'command and options')."""
    entry = {"argv": list(argv), "started": time.strftime("%Y-%m-%dT%H:%M:%S", time.localtime(started)),
             "started_unix": started, "seconds": round(seconds, 2)}
    with open(Path(ws) / HISTORY, "a") as f:
        f.write(json.dumps(entry) + "\n")


def history(ws: Workspace) -> list[dict]:
    p = ws.path(HISTORY)
    if not p.exists():
        return []
    out = []
    for line in p.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue  # a torn line from a killed process: skip it
    return out


def _created_unix(m: dict) -> float | None:
    if isinstance(m.get("created_unix"), (int, float)):
        return float(m["created_unix"])
    try:  # manifests written before created_unix: whole seconds only
        return time.mktime(time.strptime(m["created"], "%Y-%m-%dT%H:%M:%S"))
    except (KeyError, ValueError, TypeError):
        return None


def stages(ws: Workspace, since: float | None) -> list[dict]:
    """One row per stage: state (ran now / cached / stale / not run), seconds, peak memory, key.

    'ran' means the manifest was written during the last command (``since``, its start time);
    'stale' that a stage it reads has been rerun with another key since (rerun it to update)."""
    manifests = {s: ws.manifest(s) for s in STAGE_ORDER}
    rows = []
    for s in STAGE_ORDER:
        m = manifests[s]
        if m is None:
            rows.append({"stage": s, "state": "not run"})
            continue
        up = m.get("upstream") or {}
        stale = [u for u in READS.get(s, ())
                 if u in up and manifests.get(u) and up[u] != manifests[u].get("key")]
        created = _created_unix(m)
        # Whole-second manifests (older ones) can only be compared with the command's whole second.
        start = None if since is None else (since if "created_unix" in m else int(since))
        ran_now = start is not None and created is not None and created >= start
        state = "stale" if stale else ("ran" if ran_now else "cached")
        rows.append({"stage": s, "state": state, "stale_because": stale, "seconds": m.get("seconds"),
                     "peak_rss_mb": m.get("peak_rss_mb"), "key": m.get("key"), "created": m.get("created"),
                     "options": m.get("options", {}), "manifest": m})
    return rows


def views(ws: Workspace) -> list[dict]:
    """Per view: its id and the preview files that exist (image, depth, confidence, normals)."""
    if not ws.cams_dir.is_dir():
        return []
    ids = sorted(i for p in ws.cams_dir.glob("*_cam.txt") if (i := numeric_id(p.name)) is not None)
    out = []
    try:  # images/ may live under WS/mvs/ (the sfm manifest's layout); links are relative to WS
        images = ws.images_dir.relative_to(ws.root).as_posix()
    except ValueError:
        images = None
    for v in ids:
        name = view_name(v)
        row = {"id": v, "name": name}
        for ext in (".jpg", ".png", ".jpeg"):
            if images is not None and (ws.images_dir / f"{name}{ext}").exists():
                row["image"] = f"{images}/{name}{ext}"
                break
        for kind in ("depth", "confidence", "normals"):
            if ws.path(kind, f"{name}.png").exists():
                row[kind] = f"{kind}/{name}.png"
        out.append(row)
    return out


def evaluations(ws: Workspace) -> list[dict]:
    """`gomvs eval` reports inside the workspace (WS/<cloud>_eval/, WS/eval_*/): report.json and plots."""
    found = []
    for p in sorted(set(ws.root.glob("*_eval/report.json")) | set(ws.root.glob("eval_*/report.json"))):
        try:
            rep = json.loads(p.read_text())
        except (OSError, json.JSONDecodeError):
            continue
        rep["folder"] = p.parent.name
        rep["plots"] = [f"{p.parent.name}/{f}" for r in rep.get("results", []) for f in r.get("files", [])
                        if f.endswith(".png") and (p.parent / f).exists()]
        found.append(rep)
    return found


def sparse_points(ws: Workspace, limit: int = 60_000):
    """SfM's sparse points (xyz [N,3], rgb [N,3]) from WS/sfm's COLMAP model, or None (import)."""
    for model in (ws.path("sfm", "undistorted", "sparse"), ws.path("sfm", "sparse_raw", "0")):
        if (model / "points3D.bin").exists() or (model / "points3D.txt").exists():
            break
    else:
        return None
    import numpy as np
    import pycolmap

    try:
        rec = pycolmap.Reconstruction(str(model))
    except Exception:  # a damaged model only costs the report its dots
        return None
    pts = list(rec.points3D.values())[:limit]
    if not pts:
        return None
    return (np.array([p.xyz for p in pts], np.float64), np.array([p.color for p in pts], np.uint8))
