"""`gomvs reconstruct`: the whole chain, cameras -> normals -> depth -> fuse, reusing the cache.

Each stage is skipped when its manifest key matches (its options and its upstream keys), so a
rerun with only a changed fusion option redoes fusion only. Without a monocular normal checkpoint
the normals stage records that normals come from the coarse depth during the depth stage; without
a GoMVS checkpoint the depth stage uses the training-free method.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

from . import log
from .cameras.sfm import SfmConf
from .depth import DepthConf
from .errors import GomvsError
from .fusion import FuseConf
from .mesh import MeshConf
from .normals.stage import NormalsConf
from .workspace import StageResult, Workspace, exclusive


@dataclass
class ReconstructConf:
    sfm: SfmConf = field(default_factory=SfmConf)
    normals: NormalsConf = field(default_factory=NormalsConf)
    depth: DepthConf = field(default_factory=DepthConf)
    fuse: FuseConf = field(default_factory=FuseConf)
    mesh: MeshConf | None = None
    """None: the chain ends at the fused cloud; a MeshConf adds the mesh stage."""
    refine_poses: bool = False
    """A scene with cameras: bundle-adjust them on import (`gomvs import --refine-poses`)."""


def has_cameras(folder: Path, owned=lambda p: False) -> bool:
    """An MVSNet-layout scene (cams/) or a COLMAP model (cameras.txt|bin somewhere below).
    ``owned(path)``: the workspace's own outputs, left out when the folder holds the workspace."""
    if (folder / "cams").is_dir() and not owned(folder / "cams"):
        return True
    patterns = [f"{'*/' * depth}cameras.{ext}" for depth in range(3) for ext in ("bin", "txt")]
    return any(not owned(p) for pat in patterns for p in folder.glob(pat))


@exclusive
def run(ws: Workspace, images: Path, conf: ReconstructConf, force: bool = False) -> dict[str, StageResult]:
    """Run every stage in order. Returns {stage: its result} (``.ran`` False for a cache hit)."""
    from . import depth, fusion
    from .cameras import import_scene, sfm
    from .normals import stage as normals

    timer = log.Timer()
    images = Path(images)
    if has_cameras(images, ws.is_owned):
        # A scene that already has cameras (MVSNet layout or a COLMAP model) enters by import.
        log.logger.info(f"{images} already has cameras: importing them instead of running SfM")
        unused = [flag for flag, given in (("--intrinsics", conf.sfm.intrinsics is not None),
                                           ("--refine-intrinsics", conf.sfm.refine_intrinsics != "none"),
                                           ("--matcher", conf.sfm.matcher != "auto")) if given]
        if unused:  # SfM options: said, not silently dropped
            log.warn(f"{images} already has cameras, which are imported: {', '.join(unused)} "
                     "not used (SfM options; run `gomvs sfm` on the photos alone to use them)")
        # Its own depth maps, if any, are not taken in: the chain computes depth itself.
        imp = import_scene.ImportConf(scene=images, depth=False, refine_poses=conf.refine_poses)
        cameras = lambda: import_scene.run(ws, imp, force=force)  # noqa: E731
    elif conf.refine_poses:
        raise GomvsError(f"{images}: --refine-poses refines the cameras a scene comes with (cams/), and this folder "
                         "has none; SfM's own poses are bundle-adjusted already: drop --refine-poses")
    else:
        cameras = lambda: sfm.run(ws, replace(conf.sfm, images=images), force=force)  # noqa: E731
    steps = (
        ("sfm", cameras),
        ("normals", lambda: normals.run(ws, conf.normals, force=force)),
        ("depth", lambda: depth.run(ws, conf.depth, force=force)),
        ("fuse", lambda: fusion.run(ws, conf.fuse, force=force)),
    )
    if conf.mesh is not None:
        from . import mesh

        steps += (("mesh", lambda: mesh.run(ws, conf.mesh, force=force)),)
    done: dict[str, StageResult] = {}
    for name, step in steps:
        done[name] = step()
        if not done[name].ran:
            log.logger.info(f"{name}: cache hit (same options and inputs), skipped")
    ran = [k for k, r in done.items() if r.ran]
    log.summary("reconstruct", f"ran {', '.join(ran) or 'nothing (all cached)'}", timer.elapsed,
                str(ws.fused_path))
    return done
