"""A stage in progress (:class:`StageRun`) and what a stage returns (:class:`StageResult`).

``Workspace.begin`` (workspace.py) makes a StageRun: the stage writes its outputs under
``run.dir`` (a mirror of the workspace), then :meth:`StageRun.commit` moves them in and writes the
manifest last. Stages done as a whole swap each output path at once; per-view stages (normals,
depth) replace files view by view, so a subset run keeps the other views, and a commit cut short
(SIGKILL) leaves files that disagree with the old manifest's records, which the next run recomputes.
"""

from __future__ import annotations

import hashlib
import json
import os
import resource
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Iterable

from . import __version__
from . import records as rec
from .io import atomic_write_bytes, numeric_id

if TYPE_CHECKING:
    from .workspace import Workspace


def view_of(rel: str) -> int | None:
    """The view id a per-view output file belongs to (``confidence/00000003_1.pfm`` -> 3)."""
    return numeric_id(rel.rsplit("/", 1)[-1])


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
    """A stage in progress: write outputs under ``self.dir`` (mirrors WS), then :meth:`commit`.

    ``keep``: views (and their keys) whose files already in the workspace are carried into the
    result unchanged; :meth:`pending` never lists them.
    """

    ws: Workspace
    stage: str
    key: str
    options: dict
    upstream: dict
    dir: Path
    outputs: tuple[str, ...] = ()
    """The workspace paths the stage owns (workspace.STAGE_OUTPUTS)."""
    views: list[int] | None = None
    partial: bool = False
    keep: dict[int, str] = field(default_factory=dict)
    layout: dict[str, str] = field(default_factory=dict)
    protect: list[Path] = field(default_factory=list)
    prev: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.dir.mkdir(parents=True, exist_ok=True)
        self.t0 = time.time()
        self.resumed = 0
        self.kept = 0
        self.children_rss0 = _reset_peak_rss()

    def out(self, *parts: str) -> Path:
        """Path of an output inside staging (the parent folder is created)."""
        p = self.dir.joinpath(*parts)
        p.parent.mkdir(parents=True, exist_ok=True)
        return p

    def clear(self) -> None:
        """Start from an empty staging folder (stages that never resume from staging)."""
        shutil.rmtree(self.dir, ignore_errors=True)
        self.dir.mkdir(parents=True, exist_ok=True)

    def pending(self, views: Iterable[int], files: Callable[[int], list[str]]) -> list[int]:
        """Views still to compute: not kept from the workspace and not all in staging yet (per-view
        resume under the same key)."""
        views = list(views)
        fresh = [v for v in views if v not in self.keep]
        todo = [v for v in fresh if not all((self.dir / f).exists() for f in files(v))]
        self.kept = len(views) - len(fresh)
        self.resumed = len(fresh) - len(todo)
        return todo

    def held_after(self) -> list[int]:
        """The views a per-view stage will hold once committed: kept ones and those staged."""
        staged = {v for rel in self.outputs for p in rec.files_under(self.dir, [rel])
                  if (v := view_of(p)) is not None}
        return sorted(staged | set(self.keep))

    # ------------------------------------------------------------------ commit
    def _protected(self, p: Path) -> bool:
        r = p.resolve()
        return any(r == i or r in i.parents for i in self.protect)

    def _swap_whole(self, trash: Path) -> list[str]:
        """Replace each output path as a whole (stages that are done as a whole)."""
        root, written = self.ws.root, []
        finals = {rel: self.layout.get(rel, rel) for rel in self.outputs}
        stale = [o for o in self.prev.get("outputs", []) if o not in finals.values()]
        for old in stale:  # e.g. outputs of a run that used the other layout
            p = root / old
            if p.exists() and not self._protected(p):
                (trash / "stale" / old).parent.mkdir(parents=True, exist_ok=True)
                os.replace(p, trash / "stale" / old)
        for rel, fin in finals.items():
            staged, final = self.dir / rel, root / fin
            if final.exists() and not self._protected(final):
                (trash / rel).parent.mkdir(parents=True, exist_ok=True)
                os.replace(final, trash / rel)
            if staged.exists():
                final.parent.mkdir(parents=True, exist_ok=True)
                os.replace(staged, final)
                written.append(fin)
        return written

    def _merge_views(self, trash: Path) -> list[str]:
        """Per-view stages: replace files view by view, keeping the files of ``keep`` views."""
        root, written = self.ws.root, []
        for rel in self.outputs:
            final = root / rel
            if final.is_dir():
                for p in rec.files_under(root, [rel]):
                    v = view_of(p)
                    if p == f"{self.stage}/manifest.json" or (v is not None and v in self.keep):
                        continue
                    (trash / p).parent.mkdir(parents=True, exist_ok=True)
                    os.replace(root / p, trash / p)
            elif final.exists():
                os.replace(final, trash / rel)
            for p in rec.files_under(self.dir, [rel]):
                if view_of(p) in self.keep:
                    continue  # the workspace's copy of a kept view wins
                (root / p).parent.mkdir(parents=True, exist_ok=True)
                os.replace(self.dir / p, root / p)
            if final.exists() and (rel != self.stage or any(final.iterdir())):
                written.append(rel)
        return written

    def _drop_temporaries(self) -> None:
        """Half-written files of a killed earlier run (same key) must not be moved in with the rest."""
        places = [self.dir / rel for rel in self.outputs]
        places += [p for rel in self.outputs if not self._protected(p := self.ws.root / self.layout.get(rel, rel))]
        for p in places:
            for dirpath, _, names in os.walk(p) if p.is_dir() else ():
                for n in names:
                    if rec.is_temporary(n):
                        Path(dirpath, n).unlink(missing_ok=True)

    def commit(self, info: dict | None = None) -> StageResult:
        """Move the staged outputs into the workspace, then write the manifest last."""
        root = self.ws.root
        self._drop_temporaries()
        (self.dir / self.stage).mkdir(exist_ok=True)
        trash = root / ".staging" / f"trash-{self.stage}-{self.key}"
        shutil.rmtree(trash, ignore_errors=True)
        trash.mkdir(parents=True)
        per_view = self.views is not None
        written = self._merge_views(trash) if per_view else self._swap_whole(trash)
        files = rec.record_files(root, [f for f in rec.files_under(root, written)
                                        if f != f"{self.stage}/manifest.json"], self.prev.get("files"))
        manifest = {
            "stage": self.stage,
            "key": self.key,
            "version": __version__,
            "options": self.options,
            "upstream": self.upstream,
            "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
            "created_unix": round(time.time(), 3),  # the report tells "ran now" from "cached" by it
            "seconds": round(time.time() - self.t0, 3),
            "resumed_views": self.resumed,
            "peak_rss_mb": _peak_rss_mb(self.children_rss0),
            "outputs": written,
            **(info or {}),
        }
        if self.layout:
            manifest["layout"] = self.layout
        if per_view:
            held = sorted({v for f in files if (v := view_of(f)) is not None})
            keys = {v: self.keep.get(v, self.key) for v in held}
            groups: dict[str, list[int]] = {}
            for v, k in keys.items():
                groups.setdefault(k, []).append(v)
            if set(groups) - {self.key}:  # views under several keys: downstream sees the mixture
                manifest["key"] = "mix-" + hashlib.sha256(json.dumps(groups, sort_keys=True).encode()).hexdigest()[:8]
            manifest.update(views=held, view_keys=groups, kept_views=self.kept)
        manifest["files"] = files
        atomic_write_bytes(self.ws.manifest_path(self.stage), rec.dumps_manifest(manifest).encode())
        shutil.rmtree(trash, ignore_errors=True)
        shutil.rmtree(self.dir, ignore_errors=True)
        if not self.partial:  # superseded: resumable work of this stage under other keys
            for old in (root / ".staging").glob(f"{self.stage}-*"):
                shutil.rmtree(old, ignore_errors=True) if old.is_dir() else old.unlink(missing_ok=True)
        return StageResult(self.ws, self.stage, ran=True, manifest=manifest)


def _reset_peak_rss() -> float:
    """Restart this process's peak-RSS count (Linux: clear_refs 5 resets VmHWM), so each stage of
    one `gomvs reconstruct` records its own peak. Returns the children's peak so far (MB)."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
    except OSError:
        pass  # not Linux, or not allowed: the peak then covers the process so far
    return resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024


def _peak_rss_mb(children_before: float) -> float:
    """Peak resident memory (MB) since _reset_peak_rss: this process's VmHWM, or the largest child
    process (COLMAP / worker processes) when one that ended during the stage peaked higher."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                peak = int(line.split()[1]) / 1024
    except OSError:
        pass
    children = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    return round(max(peak, children if children > children_before else 0.0), 1)
