"""`gomvs reconstruct`: the whole chain, sfm -> normals -> depth -> fuse, reusing the cache.

Each stage is skipped when its manifest key matches (its options and its upstream keys), so a
rerun with only a changed fusion option redoes fusion only. Without a monocular normal checkpoint
the normals stage records that normals come from the coarse depth during the depth stage; without
a GoMVS checkpoint the depth stage uses the training-free method.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

from . import log
from .depth import DepthConf
from .fusion import FuseConf
from .normals.stage import NormalsConf
from .sfm import SfmConf
from .workspace import Workspace


@dataclass
class ReconstructConf:
    sfm: SfmConf = field(default_factory=SfmConf)
    normals: NormalsConf = field(default_factory=NormalsConf)
    depth: DepthConf = field(default_factory=DepthConf)
    fuse: FuseConf = field(default_factory=FuseConf)


def has_cameras(folder: Path) -> bool:
    """An MVSNet-layout scene (cams/) or a COLMAP model (cameras.txt|bin somewhere below)."""
    if (folder / "cams").is_dir():
        return True
    patterns = [f"{'*/' * depth}cameras.{ext}" for depth in range(3) for ext in ("bin", "txt")]
    return any(any(folder.glob(p)) for p in patterns)


def _stamp(ws: Workspace, stage: str) -> tuple[int, int] | None:
    p = ws.manifest_path(stage)
    if not p.exists():
        return None
    st = p.stat()
    return st.st_ino, st.st_mtime_ns


def run(ws: Workspace, images: Path, conf: ReconstructConf, force: bool = False) -> dict[str, str]:
    """Run every stage in order. Returns {stage: "ran" | "cached"}."""
    from . import depth, fusion, import_scene, sfm
    from .normals import stage as normals

    timer = log.Timer()
    done: dict[str, str] = {}
    images = Path(images)
    if has_cameras(images):
        # A scene that already has cameras (MVSNet layout or a COLMAP model) enters by import.
        log.logger.info(f"{images} already has cameras: importing them instead of running SfM")
        cameras = lambda: import_scene.run(ws, import_scene.ImportConf(scene=images), force=force)  # noqa: E731
    else:
        cameras = lambda: sfm.run(ws, replace(conf.sfm, images=images), force=force)  # noqa: E731
    steps = (
        ("sfm", cameras),
        ("normals", lambda: normals.run(ws, conf.normals, force=force)),
        ("depth", lambda: depth.run(ws, conf.depth, force=force)),
        ("fuse", lambda: fusion.run(ws, conf.fuse, force=force)),
    )
    for name, step in steps:
        before = _stamp(ws, name)
        step()
        # A stage that ran rewrote its manifest (atomic rename: a new inode); a cache hit left it alone.
        cached = before is not None and before == _stamp(ws, name)
        done[name] = "cached" if cached else "ran"
        if cached:
            log.logger.info(f"{name}: cache hit (same options and inputs), skipped")
    ran = [k for k, v in done.items() if v == "ran"]
    log.summary("reconstruct", f"ran {', '.join(ran) or 'nothing (all cached)'}", timer.elapsed,
                str(ws.fused_path))
    return done
