"""The workspace and its cache (shared/DESIGN.md, "Workspace and cache").

One folder per scene. Every stage works in a staging folder ``WS/.staging/<stage>-<key>/`` that
mirrors the outputs it owns; only when the stage succeeds are those outputs moved into the
workspace and the stage manifest (``WS/<stage>/manifest.json``) written, last and atomically.
So a failed or interrupted stage leaves the workspace as it was, while per-view results already
written to staging under the same key are kept and resumed by the next run. A staging folder is
only ever removed by a run that succeeded (or by ``--force`` for its own key): a failing command
never discards another run's resumable work.

A stage's key hashes its name, effective options, the package version and the keys of the
stages it read: a matching key is a cache hit; any change upstream changes every key downstream.
A hit also needs the outputs to be as the stage wrote them: the manifest records every output
file's size, mtime and digest (records.py), checked with one ``stat`` per file on every hit
(content digests with ``Workspace(verify=True)``, the commands' ``--verify``). A stage that reads a
damaged upstream stage stops with one line naming the file and the command that repairs it.

Per-view stages (normals, depth) pass ``views`` to :meth:`Workspace.begin`: the manifest then
says which views it holds under which key (``view_keys``), a run recomputes only the views that
are missing, damaged or under another key, and a subset run (``partial=True``, ``--views``) adds
or replaces those views and keeps the others.

Every command that writes holds the workspace lock for its whole run (lock.py, :func:`exclusive`).
Inputs are never written: :meth:`Workspace.plan_layout` moves the MVSNet outputs (images/, cams/,
pair.txt) to ``WS/mvs/`` when a command's input folder is one of them (COLMAP's project habit,
photos in ``WS/images``) and refuses inputs inside any other output; readers resolve the layout
through the sfm manifest (``images_dir``, ``cams_dir``, ``pair_path``).
"""

from __future__ import annotations

import functools
import hashlib
import json
import shutil
import tempfile
from pathlib import Path
from typing import Callable, Iterable

from . import __version__
from . import records as rec
from .errors import GomvsError
from .io import Camera, Pairs, atomic_write_bytes, numeric_id, read_cam, read_pair, view_name
from .lock import ensure_held, workspace_lock
from .lock import held as lock_held
from .staging import StageResult, StageRun, view_of

# Which workspace paths each stage owns (relative to WS), and where its manifest lives.
STAGE_OUTPUTS: dict[str, tuple[str, ...]] = {
    "sfm": ("sfm", "images", "cams", "pair.txt"),
    "normals": ("normals",),
    "depth": ("depth", "confidence"),
    "fuse": ("fuse", "fused.ply"),
    "mesh": ("mesh", "mesh.ply"),
}
# The stage each one reads; a rerun upstream reruns these.
STAGE_ORDER = ("sfm", "normals", "depth", "fuse", "mesh")
# The sfm stage's MVSNet outputs move under this folder when an input sits where they belong.
RELOCATABLE = ("images", "cams", "pair.txt")
MVS_DIR = "mvs"


def stage_key(stage: str, options: dict, upstream: dict[str, str | None]) -> str:
    """sha256 of the canonical JSON of (stage, options, version, upstream keys), 12 hex digits."""
    blob = json.dumps({"stage": stage, "options": options, "version": __version__, "upstream": upstream},
                      sort_keys=True, default=str, separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()[:12]


def exclusive(fn: Callable) -> Callable:
    """Decorate a stage's ``run(ws, ...)``: it holds the workspace lock for its whole run."""

    @functools.wraps(fn)
    def run(ws: "Workspace", *args, **kwargs):
        with workspace_lock(ws.root, fn.__module__.removeprefix("pipelines.")):
            return fn(ws, *args, **kwargs)

    return run


class Workspace:
    """Paths and readers for one scene folder (MVSNet layout plus stage folders).

    ``verify``: a cache hit checks the content digest of every output file, not only its stat.
    """

    def __init__(self, root: Path | str, verify: bool = False):
        self.root = Path(root).expanduser().absolute()
        self.verify = verify
        self._layout: tuple[tuple, dict] | None = None

    # ------------------------------------------------------------------ paths
    def path(self, *parts: str) -> Path:
        return self.root.joinpath(*parts)

    def layout(self) -> dict[str, str]:
        """Where the sfm stage put its MVSNet outputs ({} = the default places), from its manifest."""
        p = self.manifest_path("sfm")
        try:
            st = p.stat()
            sig = (st.st_mtime_ns, st.st_size, st.st_ino)
        except OSError:
            return {}
        if self._layout is None or self._layout[0] != sig:
            self._layout = (sig, (self.manifest("sfm") or {}).get("layout") or {})
        return self._layout[1]

    def _final(self, rel: str) -> Path:
        return self.root / self.layout().get(rel, rel)

    @property
    def images_dir(self) -> Path:
        return self._final("images")

    @property
    def cams_dir(self) -> Path:
        return self._final("cams")

    @property
    def pair_path(self) -> Path:
        return self._final("pair.txt")

    @property
    def fused_path(self) -> Path:
        return self.root / "fused.ply"

    def cam_path(self, view: int) -> Path:
        return self.cams_dir / f"{view_name(view)}_cam.txt"

    def image_path(self, view: int) -> Path:
        folder = self.images_dir
        for ext in (".jpg", ".png", ".jpeg"):
            p = folder / f"{view_name(view)}{ext}"
            if p.exists():
                return p
        raise GomvsError(f"{folder}: no image for view {view} ({view_name(view)}.jpg or .png)")

    def owned(self) -> list[Path]:
        """Every path a stage manifest says it wrote, and the staging folder: not user data."""
        out = [self.root / ".staging"]
        for stage in STAGE_ORDER:
            out += [self.root / o for o in (self.manifest(stage) or {}).get("outputs", [])]
            out.append(self.root / stage)
        return out

    def is_owned(self, path: Path | str) -> bool:
        """Whether ``path`` is (inside) something a stage of this workspace wrote: a scene finder
        that searches a folder holding the workspace must not take our own outputs for input."""
        p = Path(path).expanduser().resolve()
        return any(p == o or o in p.parents for o in (q.resolve() for q in self.owned()))

    def plan_layout(self, inputs: Iterable[Path | str]) -> dict[str, str]:
        """Where the sfm stage's outputs go so that no input is written into, moved or deleted.

        An input that is (or lies inside) images/, cams/ or pair.txt moves those three to
        ``WS/mvs/``; one inside any other output (sfm/, depth/, .staging ...) is refused with one
        line. Inputs that merely contain the workspace, or sit beside its outputs, are fine.
        """
        root = self.root.resolve()
        ins = [Path(p).expanduser().resolve() for p in inputs]

        def hit(rel: str) -> Path | None:
            p = root / rel
            return next((i for i in ins if i == p or p in i.parents), None)

        for stage, rels in STAGE_OUTPUTS.items():
            for rel in rels:
                if (stage == "sfm" and rel in RELOCATABLE) or (i := hit(rel)) is None:
                    continue
                raise GomvsError(f"{i}: this input lies inside {root / rel}, which the {stage} stage replaces; "
                                 "move it out of the workspace (e.g. to WS/photos) or choose another -w folder")
        for rel in (".staging", MVS_DIR):
            if (i := hit(rel)) is not None:
                raise GomvsError(f"{i}: this input lies inside {root / rel}, which gomvs writes; move it out of "
                                 "the workspace (e.g. to WS/photos) or choose another -w folder")
        if any(hit(rel) for rel in RELOCATABLE):
            return {rel: f"{MVS_DIR}/{rel}" for rel in RELOCATABLE}
        return {}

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

    def damage(self, stage: str, m: dict | None = None) -> dict[str, str]:
        """{file: what is wrong} for the stage's outputs that are not as it wrote them ({}: intact).

        Manifests from before file records are trusted when their outputs exist."""
        m = self.manifest(stage) if m is None else m
        if not m:
            return {}
        files = m.get("files")
        if files is None:
            return {o: "missing" for o in m.get("outputs", []) if not self.path(o).exists()}
        before = {k: list(v) for k, v in files.items()}
        bad = rec.damaged(self.root, files, self.verify)
        if not bad and files != before and lock_held(self.root):
            # Same content, new mtimes (a copied workspace): save them so the next hit is a stat again.
            try:
                atomic_write_bytes(self.manifest_path(stage), rec.dumps_manifest(m).encode())
            except OSError:
                pass
        return bad

    def _intact(self, stage: str, m: dict, hint: str) -> None:
        """Raise one line when an upstream stage's outputs were damaged since it wrote them."""
        bad = self.damage(stage, m)
        if bad:
            rel, why = next(iter(bad.items()))
            more = f" (and {len(bad) - 1} more)" if len(bad) > 1 else ""
            raise GomvsError(f"{self.path(rel)}: {why} since the {stage} stage wrote it{more}; {hint}")

    def _repair_hint(self, stage: str) -> str:
        cmd = (f"`gomvs sfm IMAGES -w {self.root}` or `gomvs import SCENE -w {self.root}`" if stage == "sfm"
               else f"`gomvs {stage} -w {self.root}`")
        return f"rerun {cmd} (or `gomvs reconstruct`) to recompute what changed"

    def key(self, stage: str) -> str | None:
        """The stage's key, for a stage that reads it (None: not run). Damaged outputs raise."""
        m = self.manifest(stage)
        if not m:
            return None
        self._intact(stage, m, self._repair_hint(stage))
        return m.get("key")

    def require_key(self, stage: str, hint: str) -> str:
        k = self.key(stage)
        if k is None:
            raise GomvsError(f"{self.root}: the {stage} stage has not run in this workspace; {hint}")
        return k

    def ensure_writable(self) -> None:
        try:
            self.root.mkdir(parents=True, exist_ok=True)
            # An unnamed file (O_TMPFILE on Linux): a named probe outlived a SIGKILL between its
            # write and unlink, and the workspace then held a stray file (the fault-injection test).
            with tempfile.TemporaryFile(dir=self.root) as probe:
                probe.write(b"x")
        except OSError as e:
            raise GomvsError(f"{self.root}: workspace is not writable ({e.strerror}); choose another -w folder") from None
        ensure_held(self.root)  # a command that opened its lock scope before the folder existed

    # ------------------------------------------------------------------ stage runs
    def _held(self, m: dict | None, bad: dict[str, str]) -> dict[int, str]:
        """{view: key} of the views a per-view stage's manifest holds with intact files."""
        if not m:
            return {}
        if "view_keys" in m:
            held = {int(v): k for k, vs in m["view_keys"].items() for v in vs}
        else:  # a manifest from before view_keys: every view it lists, under its key
            vs = m.get("views") if isinstance(m.get("views"), list) else m.get("options", {}).get("views")
            held = {int(v): m["key"] for v in vs or []}
        for rel in bad:
            v = view_of(rel)
            if v is None:
                return {}  # a stage-level file is damaged: trust no view
            held.pop(v, None)
        return held

    def cached(self, stage: str, options: dict, upstream: dict[str, str | None],
               views: list[int] | None = None, partial: bool = False) -> bool:
        """True when the stage's manifest has this key and its outputs are as it wrote them
        (per-view stages: every one of ``views`` is held under this key)."""
        m = self.manifest(stage)
        if not m:
            return False
        key = stage_key(stage, options, upstream)
        if views is None:
            return m.get("key") == key and not self.damage(stage, m)
        held = self._held(m, self.damage(stage, m))
        return all(held.get(v) == key for v in views) and (partial or m.get("key") == key)

    def tidy(self, stage: str, key: str) -> None:
        """After a full cache hit: staging of this very key was left by a run killed after its
        manifest was written (everything it holds is committed), so nothing is lost by removing it."""
        for old in (self.root / ".staging" / f"{stage}-{key}", self.root / ".staging" / f"trash-{stage}-{key}"):
            shutil.rmtree(old, ignore_errors=True)

    def hit(self, stage: str) -> StageResult:
        """The result of a stage that was a cache hit: its manifest as it stands."""
        return StageResult(self, stage, ran=False, manifest=self.manifest(stage) or {})

    def begin(self, stage: str, options: dict, upstream: dict[str, str | None], force: bool = False,
              views: list[int] | None = None, partial: bool = False, layout: dict[str, str] | None = None,
              protect: Iterable[Path] = ()) -> StageRun | None:
        """Start a stage. Returns None on a cache hit, else a :class:`StageRun`.

        views: a per-view stage's views to deliver (their files are named by view id); None for a
            stage that is done as a whole. partial: a subset run (``--views``): views not listed are
            kept as they are. layout/protect: the sfm stage's output places and its inputs (never
            moved or deleted).
        """
        self.ensure_writable()
        key = stage_key(stage, options, upstream)
        if not force and self.cached(stage, options, upstream, views, partial):
            if not partial:
                self.tidy(stage, key)
            return None
        m = self.manifest(stage)
        keep: dict[int, str] = {}
        if views is not None and m:
            held = self._held(m, self.damage(stage, m))
            want = set(views)
            keep = {v: k for v, k in held.items() if v in want and k == key and not force}
            if partial and m.get("upstream") == upstream:  # views computed on the same cameras and normals
                keep.update({v: k for v, k in held.items() if v not in want})
        staging = self.root / ".staging" / (f"{stage}-{key}-force" if force else f"{stage}-{key}")
        if force:
            shutil.rmtree(staging, ignore_errors=True)  # --force recomputes: only its own staging goes
        return StageRun(self, stage, key, options, upstream, staging, STAGE_OUTPUTS[stage], views=views,
                        partial=partial, keep=keep, layout=dict(layout or {}),
                        protect=[Path(p).resolve() for p in protect], prev=m or {})


__all__ = ["STAGE_OUTPUTS", "StageResult", "StageRun", "Workspace", "exclusive", "stage_key"]
