"""The workspace and its cache (shared/DESIGN.md, "Workspace and cache").

One folder per scene. Every stage works in a staging folder ``WS/.staging/<stage>-<key>/`` that
mirrors the outputs it owns; only when the stage succeeds are those outputs swapped into the
workspace and the stage manifest (``WS/<stage>/manifest.json``) written, last and atomically.
So a failed or interrupted stage leaves the workspace as it was, while per-view results already
written to staging under the same key are kept and resumed by the next run.

A stage's key hashes its name, effective options, the package version and the keys of the
stages it read: a matching key is a cache hit; any change upstream changes every key downstream.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable

from . import __version__
from .errors import GomvsError
from .io import Camera, Pairs, atomic_write_bytes, numeric_id, read_cam, read_pair, view_name

# Which workspace paths each stage owns (relative to WS), and where its manifest lives.
STAGE_OUTPUTS: dict[str, tuple[str, ...]] = {
    "sfm": ("sfm", "images", "cams", "pair.txt"),
    "normals": ("normals",),
    "depth": ("depth", "confidence"),
    "fuse": ("fuse", "fused.ply"),
}
# The stage each one reads; a rerun upstream reruns these.
STAGE_ORDER = ("sfm", "normals", "depth", "fuse")


def stage_key(stage: str, options: dict, upstream: dict[str, str | None]) -> str:
    """sha256 of the canonical JSON of (stage, options, version, upstream keys), 12 hex digits."""
    blob = json.dumps({"stage": stage, "options": options, "version": __version__, "upstream": upstream},
                      sort_keys=True, default=str, separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()[:12]


class Workspace:
    """Paths and readers for one scene folder (MVSNet layout plus stage folders)."""

    def __init__(self, root: Path | str):
        self.root = Path(root).expanduser().absolute()

    # ------------------------------------------------------------------ paths
    def path(self, *parts: str) -> Path:
        return self.root.joinpath(*parts)

    @property
    def images_dir(self) -> Path:
        return self.root / "images"

    @property
    def cams_dir(self) -> Path:
        return self.root / "cams"

    @property
    def pair_path(self) -> Path:
        return self.root / "pair.txt"

    @property
    def fused_path(self) -> Path:
        return self.root / "fused.ply"

    def cam_path(self, view: int) -> Path:
        return self.cams_dir / f"{view_name(view)}_cam.txt"

    def image_path(self, view: int) -> Path:
        for ext in (".jpg", ".png", ".jpeg"):
            p = self.images_dir / f"{view_name(view)}{ext}"
            if p.exists():
                return p
        raise GomvsError(f"{self.images_dir}: no image for view {view} ({view_name(view)}.jpg or .png)")

    # ------------------------------------------------------------------ scene readers
    def require_scene(self) -> None:
        """The MVSNet layout must be there; say which command makes it when it is not."""
        for p in (self.images_dir, self.cams_dir, self.pair_path):
            if not p.exists():
                raise GomvsError(f"{self.root}: no {p.name} in the workspace; run `gomvs sfm IMAGES -w {self.root}` "
                                 f"or `gomvs import SCENE -w {self.root}` first")

    def view_ids(self) -> list[int]:
        ids = sorted(i for p in self.cams_dir.glob("*_cam.txt") if (i := numeric_id(p.name)) is not None)
        if not ids:
            raise GomvsError(f"{self.cams_dir}: no cam files (XXXXXXXX_cam.txt)")
        return ids

    def camera(self, view: int) -> Camera:
        return read_cam(self.cam_path(view))

    def pairs(self) -> Pairs:
        return read_pair(self.pair_path)

    # ------------------------------------------------------------------ manifests
    def manifest_path(self, stage: str) -> Path:
        return self.root / stage / "manifest.json"

    def manifest(self, stage: str) -> dict | None:
        p = self.manifest_path(stage)
        if not p.exists():
            return None
        try:
            return json.loads(p.read_text())
        except (OSError, json.JSONDecodeError):
            return None  # a damaged manifest means "not done"

    def key(self, stage: str) -> str | None:
        m = self.manifest(stage)
        return m.get("key") if m else None

    def require_key(self, stage: str, hint: str) -> str:
        k = self.key(stage)
        if k is None:
            raise GomvsError(f"{self.root}: the {stage} stage has not run in this workspace; {hint}")
        return k

    def ensure_writable(self) -> None:
        try:
            self.root.mkdir(parents=True, exist_ok=True)
            probe = self.root / f".write-test-{os.getpid()}"
            probe.write_bytes(b"")
            probe.unlink()
        except OSError as e:
            raise GomvsError(f"{self.root}: workspace is not writable ({e.strerror}); choose another -w folder") from None

    # ------------------------------------------------------------------ stage runs
    def cached(self, stage: str, options: dict, upstream: dict[str, str | None]) -> bool:
        """True when the stage's manifest has this key and every output it wrote is still there."""
        m = self.manifest(stage)
        return bool(m) and m.get("key") == stage_key(stage, options, upstream) and all(
            self.path(o).exists() for o in m.get("outputs", []))

    def hit(self, stage: str) -> "StageResult":
        """The result of a stage that was a cache hit: its manifest as it stands."""
        return StageResult(self, stage, ran=False, manifest=self.manifest(stage) or {})

    def begin(self, stage: str, options: dict, upstream: dict[str, str | None], force: bool = False
              ) -> "StageRun | None":
        """Start a stage. Returns None on a cache hit (same key, outputs present), else a :class:`StageRun`."""
        self.ensure_writable()
        key = stage_key(stage, options, upstream)
        if not force and self.cached(stage, options, upstream):
            return None
        staging_root = self.root / ".staging"
        for old in staging_root.glob(f"{stage}-*"):
            if old.name != f"{stage}-{key}" or force:
                shutil.rmtree(old, ignore_errors=True)
        return StageRun(self, stage, key, options, upstream, staging_root / f"{stage}-{key}")


@dataclass
class StageResult:
    """What a stage's ``run()`` returns: whether it ran (False: cache hit), its manifest, its outputs."""

    ws: Workspace
    stage: str
    ran: bool
    manifest: dict

    @property
    def cached(self) -> bool:
        return not self.ran

    @property
    def outputs(self) -> list[Path]:
        return [self.ws.path(o) for o in self.manifest.get("outputs", [])]


@dataclass
class StageRun:
    """A stage in progress: write outputs under ``self.dir`` (mirrors WS), then :meth:`commit`."""

    ws: Workspace
    stage: str
    key: str
    options: dict
    upstream: dict
    dir: Path

    def __post_init__(self) -> None:
        self.dir.mkdir(parents=True, exist_ok=True)
        self.t0 = time.time()
        self.resumed = 0

    def out(self, *parts: str) -> Path:
        """Path of an output inside staging (the parent folder is created)."""
        p = self.dir.joinpath(*parts)
        p.parent.mkdir(parents=True, exist_ok=True)
        return p

    def pending(self, views: Iterable[int], files: Callable[[int], list[str]]) -> list[int]:
        """Views whose output files are not all in staging yet (per-view resume under the same key)."""
        views = list(views)
        todo = [v for v in views if not all((self.dir / f).exists() for f in files(v))]
        self.resumed = len(views) - len(todo)
        return todo

    def commit(self, info: dict | None = None) -> StageResult:
        """Swap the staged outputs into the workspace, then write the manifest last."""
        outputs = STAGE_OUTPUTS[self.stage]
        (self.dir / self.stage).mkdir(exist_ok=True)
        trash = self.ws.root / ".staging" / f"trash-{self.stage}-{self.key}"
        shutil.rmtree(trash, ignore_errors=True)
        trash.mkdir(parents=True)
        written = []
        for rel in outputs:
            staged, final = self.dir / rel, self.ws.path(rel)
            if final.exists():
                os.replace(final, trash / rel)
            if staged.exists():
                os.replace(staged, final)
                written.append(rel)
        manifest = {
            "stage": self.stage,
            "key": self.key,
            "version": __version__,
            "options": self.options,
            "upstream": self.upstream,
            "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
            "seconds": round(time.time() - self.t0, 3),
            "resumed_views": self.resumed,
            "outputs": written,
            **(info or {}),
        }
        atomic_write_bytes(self.ws.manifest_path(self.stage),
                           (json.dumps(manifest, indent=2, sort_keys=False, default=str) + "\n").encode())
        shutil.rmtree(trash, ignore_errors=True)
        shutil.rmtree(self.dir, ignore_errors=True)
        return StageResult(self.ws, self.stage, ran=True, manifest=manifest)
