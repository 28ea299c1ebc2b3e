"""The steps of `gomvs sfm` (features, matches, mapping, undistort): their cache keys, and what a
rerun reuses of the last run or of an interrupted one (:mod:`pipelines.cameras.sfm` runs them).

``sfm/steps.json`` keeps each finished step's key, so a changed option reruns only the steps from the
first one it affects; ``sfm/mapping.json`` keeps the mapping step's record for the runs that reuse it.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path
from typing import TYPE_CHECKING

from ..workspace import Workspace

if TYPE_CHECKING:
    from .sfm import SfmConf

FOCAL_STARTS_RULE = ("below 16 deg parallax, self-calibrated, early stop, 40-image starts, principal-point "
                     "escape, 2-deg first pair, degenerate models dropped, known-camera structures, focal "
                     "lengths the pairs contradict dropped, 2-deg round under half the frames, under 3 "
                     "points an image dropped")
"""What mapping.focal_starts and the steps after it do, in the stage's options AND the mapping step's
key: a workspace mapped by older rules must be mapped again, not have its mapping step reused."""
KNOWN_CAMERA_RULE = "a held structure whose freed focal length agrees is kept"
"""The same for a given camera's mapping (given_camera.AGREE), keyed only where a camera is given."""


def _h(*parts) -> str:
    return hashlib.sha1(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:12]


REPEATABLE_RULE = {"features": "image ids in name order", "matches": "RANSAC seeded per pair",
                   "mapping": "one thread up to 40 images"}
"""What ``repeatable`` changes in each step, in that step's key (absent when False: the keys of the
workspaces made before it)."""


def step_keys(conf: SfmConf, inputs: str, camera_mode: str, matcher: str) -> dict[str, str]:
    def rule(step):
        return [REPEATABLE_RULE[step]] if conf.repeatable else []

    feat = _h("features", inputs, conf.camera_model, camera_mode, conf.intrinsics, conf.max_features,
              conf.peak_threshold, conf.max_image_size, conf.seed, *rule("features"))
    match = _h("matches", feat, matcher, conf.overlap, conf.retrieval_k, *rule("matches"))
    mapping = _h("mapping", match, conf.mapper, "distortion decided after mapping", FOCAL_STARTS_RULE,
                 *([KNOWN_CAMERA_RULE] if conf.intrinsics else []),
                 *([conf.refine_intrinsics] if conf.refine_intrinsics != "none" else []), *rule("mapping"))
    undist = _h("undistort", mapping, conf.max_size)
    return {"features": feat, "matches": match, "mapping": mapping, "undistort": undist}


def _link_or_copy(src: str, dst: str) -> None:
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def reuse_steps(ws: Workspace, sfm_dir: Path, keys: dict[str, str]) -> list[str]:
    """Bring the outputs of the leading steps whose keys match the last run's into staging."""
    done = staged_steps(ws.path("sfm", "steps.json"), keys)
    old = ws.path("sfm")
    need = {"features": ["database.db"], "matches": ["database.db"], "mapping": ["database.db", "sparse_raw"],
            "undistort": ["database.db", "sparse_raw", "undistorted"]}
    if done and not all((old / p).exists() for p in need[done[-1]]):
        return []
    for rel in need[done[-1]] if done else []:
        src, dst = old / rel, sfm_dir / rel
        if src.is_dir():
            shutil.copytree(src, dst, copy_function=_link_or_copy)
        else:
            shutil.copy2(src, dst)  # a real copy: matching writes into the database
    if "mapping" in done:  # its record, for the warnings (absent in workspaces mapped before it was kept)
        if (old / MAPPING_RECORD).exists():
            shutil.copy2(old / MAPPING_RECORD, sfm_dir / MAPPING_RECORD)
        else:
            _write_record(sfm_dir, _last_mapping(ws))
    return done


MAPPING_RECORD = "mapping.json"
"""The mapping step's record (starts tried, camera, warnings' grounds) beside its model in sfm/: a
reused mapping step carries it into the new manifest, so its warnings are not lost on the second
reuse, nor taken from a run with other options (an interrupted run's staging holds its own)."""


def _write_record(sfm_dir: Path, record: dict) -> None:
    if record:
        (sfm_dir / MAPPING_RECORD).write_text(json.dumps(record, indent=1) + "\n")


def _read_record(sfm_dir: Path) -> dict:
    try:
        return json.loads((sfm_dir / MAPPING_RECORD).read_text())
    except (OSError, json.JSONDecodeError):
        return {}


def staged_steps(progress: Path, keys: dict[str, str]) -> list[str]:
    """The leading steps recorded in ``progress`` (a step-key JSON: the last run's, or an interrupted
    run's in staging) whose keys match ``keys``."""
    try:
        prev = json.loads(progress.read_text())
    except (OSError, json.JSONDecodeError):
        return []
    done = []
    for step in ("features", "matches", "mapping", "undistort"):
        if prev.get(step) != keys[step]:
            break
        done.append(step)
    return done


def _clean(folder: Path, names: list[str]) -> None:
    """Remove what a step about to (re)run writes: an interrupted try may have left half of it."""
    for name in names:
        p = folder / name
        if p.is_dir():
            shutil.rmtree(p)
        else:
            p.unlink(missing_ok=True)


def _last_mapping(ws: Workspace) -> dict:
    """The mapping record in the committed manifest (a workspace mapped before MAPPING_RECORD was
    kept), or {}."""
    try:
        return json.loads(ws.path("sfm", "manifest.json").read_text()).get("steps", {}).get("mapping") or {}
    except (OSError, json.JSONDecodeError):
        return {}
