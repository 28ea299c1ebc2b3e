"""Depth maps made by other tools, taken in by `gomvs import` as the depth stage's outputs.

So that `gomvs fuse` (every preset, ``--dynamic`` included) runs on depth that gomvs did not compute.
Two layouts are recognised beside a scene's cameras:

- the MVSNet family's test output (GoMVS, CasMVSNet, GeoMVSNet, ...; reference/gomvs.md 3.3): per
  scan ``depth_est/XXXXXXXX.pfm`` and ``confidence/XXXXXXXX.pfm`` next to ``images/``, ``cams/`` and
  ``pair.txt``, with the per-stage ``confidence/XXXXXXXX_1|_2|_3.pfm`` where the tool writes them;
- COLMAP's dense workspace: ``stereo/depth_maps/NAME.geometric.bin`` (or ``.photometric.bin``) beside
  the undistorted ``sparse/`` model and ``images/`` (format: :mod:`pipelines.colmap_array`).

A depth map may be at another resolution than its image: it is kept as it is, and fusion scales the
camera by depth size / image size (plain K scaling, as the release's test loader and fusion do; for
COLMAP maps made with a ``max_image_size`` this is a quarter pixel off COLMAP's own centre-aligned
scaling). Every map is checked before anything is written: a view without a map (named; the rest is
fused only with ``allow_missing``), NaN or negative depth, a size that fits no camera.

The stage's key hashes the maps' bytes and the sfm key, so changed maps (or cameras) rerun fusion.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import log, preview
from ..colmap_array import read_colmap_array
from ..errors import GomvsError
from ..io import read_pfm, view_name, write_pfm
from ..workspace import StageResult, Workspace

# Fusion's photometric default for imported MVSNet-family confidences: the release's 0.03 on the
# product of the stage probabilities (a single-stage confidence passes it as easily).
IMPORT_FUSION_CONF = 0.03
MAX_ANISOTROPY = 1.25  # depth/image scale x over y: TNT's 1920x1080 -> 1920x960 is 1.125
COLMAP_KINDS = ("geometric", "photometric")


@dataclass
class Found:
    """Depth maps found in a scene, keyed by the view id they belong to (the workspace's numbering)."""

    layout: str  # "mvsnet" | "colmap"
    root: Path  # the folder that holds them (for messages and the manifest)
    depth: dict[int, Path]
    conf: dict[int, Path] = field(default_factory=dict)
    stages: dict[int, list[Path]] = field(default_factory=dict)
    kind: str | None = None  # colmap: geometric | photometric
    orphans: list[str] = field(default_factory=list)  # maps whose view has no camera

    def files(self) -> list[Path]:
        return [*self.depth.values(), *self.conf.values(), *(p for s in self.stages.values() for p in s)]


# ----------------------------------------------------------------------------------------- finding
def find_mvsnet_maps(scene: Path, view_ids: list[int]) -> Found | None:
    """``SCENE/depth_est/XXXXXXXX.pfm`` (+ ``SCENE/confidence/``), or None when there is none."""
    folder = Path(scene) / "depth_est"
    if not folder.is_dir():
        return None
    maps = {i: p for p in sorted(folder.glob("*.pfm")) if (i := _plain_id(p)) is not None}
    if not maps:
        return None
    ids = set(view_ids)
    found = Found("mvsnet", folder, {i: p for i, p in maps.items() if i in ids},
                  orphans=[p.name for i, p in maps.items() if i not in ids])
    conf_dir = Path(scene) / "confidence"
    for i in found.depth:
        c = conf_dir / f"{view_name(i)}.pfm"
        if c.is_file():
            found.conf[i] = c
        stages = [conf_dir / f"{view_name(i)}_{k}.pfm" for k in (1, 2, 3)]
        if all(s.is_file() for s in stages):
            found.stages[i] = stages
    return found


def _plain_id(p: Path) -> int | None:
    """'00000012.pfm' -> 12; per-stage files ('00000012_1.pfm') and other names -> None."""
    return int(p.stem) if p.stem.isdigit() else None


def colmap_stereo_dir(scene: Path, model: Path | None) -> Path | None:
    """The ``stereo/depth_maps`` folder of a COLMAP dense workspace in ``scene``, if any."""
    for root in ([model.parent] if model is not None else []) + [Path(scene)]:
        d = root / "stereo" / "depth_maps"
        if d.is_dir() and any(d.rglob("*.bin")):
            return d
    return None


def find_colmap_maps(depth_dir: Path, names: list[str]) -> Found:
    """``depth_maps/NAME.{geometric,photometric}.bin`` for the model's images (view k = names[k], the
    import's sorted-name numbering). Geometric maps (filtered by COLMAP's consistency check) win."""
    all_maps = sorted(str(p.relative_to(depth_dir)) for p in depth_dir.rglob("*.bin"))
    kind = next((k for k in COLMAP_KINDS if any(m.endswith(f".{k}.bin") for m in all_maps)), None)
    if kind is None:
        raise GomvsError(f"{depth_dir}: no NAME.geometric.bin or NAME.photometric.bin depth maps (COLMAP's "
                         "patch_match_stereo output)")
    suffix = f".{kind}.bin"
    by_name = {m[: -len(suffix)]: depth_dir / m for m in all_maps if m.endswith(suffix)}
    depth = {v: by_name[n] for v, n in enumerate(names) if n in by_name}
    orphans = sorted(set(by_name) - set(names))
    if not depth:
        raise GomvsError(f"{depth_dir}: none of its {len(by_name)} depth maps belongs to an image of the sparse "
                         f"model (e.g. '{next(iter(by_name))}'); the maps need the model they were made from "
                         "(import the dense workspace folder that holds sparse/, images/ and stereo/)")
    return Found("colmap", depth_dir, depth, kind=kind, orphans=orphans)


# ----------------------------------------------------------------------------------------- checking
def read_depth(path: Path) -> np.ndarray:
    """A depth map [H, W] float32 from PFM or a COLMAP .bin (one channel)."""
    d = read_colmap_array(path) if Path(path).suffix == ".bin" else read_pfm(path)
    if d.ndim != 2:
        raise GomvsError(f"{path}: a depth map must have one channel, got shape {d.shape}")
    return d


def check_depth(path: Path, d: np.ndarray, image_wh: tuple[int, int]) -> None:
    """NaN / inf / negative depth, or a size no scaling of the view's camera fits: one line each."""
    bad = ~np.isfinite(d)
    if bad.any():
        raise GomvsError(f"{path}: {int(bad.sum())} NaN or infinite depth values; no estimate must be 0 "
                         "(fix the exporting tool, or set them to 0)")
    neg = d < 0
    if neg.any():
        raise GomvsError(f"{path}: {int(neg.sum())} negative depth values (min {float(d.min()):.4g}); z-depth in "
                         "front of the camera is > 0 and 0 means no estimate (inverse or disparity maps?)")
    h, w = d.shape
    iw, ih = image_wh
    sx, sy = w / iw, h / ih
    if not (1 / 64 <= min(sx, sy) and max(sx, sy) <= 2 and max(sx, sy) / min(sx, sy) <= MAX_ANISOTROPY):
        raise GomvsError(f"{path}: a {w}x{h} depth map fits no scaling of its {iw}x{ih} image's camera; it must be "
                         "the image resized (same aspect, at most 2x larger): wrong view, or a transposed map?")


def check_missing(found: Found, view_ids: list[int], allow_missing: bool) -> list[int]:
    """The views without a map: one line naming them unless ``allow_missing``."""
    missing = [v for v in view_ids if v not in found.depth]
    if missing and not allow_missing:
        shown = ", ".join(map(str, missing[:10])) + (" ..." if len(missing) > 10 else "")
        raise GomvsError(f"{found.root}: no depth map for {len(missing)} of {len(view_ids)} views ({shown}); add "
                         "them, or give --allow-missing to fuse the other views")
    return missing


def check_all(found: Found, view_ids: list[int], image_size, allow_missing: bool
              ) -> tuple[list[int], dict[int, tuple[float, float] | None]]:
    """Every check before anything is written: (views without a map, each map's depth range)."""
    missing = check_missing(found, view_ids, allow_missing)
    if found.orphans:
        log.warn(f"{len(found.orphans)} depth map(s) in {found.root} have no camera and are ignored "
                 f"(e.g. {found.orphans[0]})")
    ranges = {}
    for v in log.track(sorted(found.depth), "checking depth maps"):
        d = read_depth(found.depth[v])
        check_depth(found.depth[v], d, image_size(v))
        ranges[v] = depth_range(d)
        for c in [found.conf.get(v), *found.stages.get(v, [])]:
            if c is None:
                continue
            hw = _pfm_hw(c)
            if hw != d.shape:
                raise GomvsError(f"{c}: confidence is {hw[1]}x{hw[0]} but its depth map {found.depth[v].name} is "
                                 f"{d.shape[1]}x{d.shape[0]}; they must match")
    return missing, ranges


def _pfm_hw(path: Path) -> tuple[int, int]:
    return read_pfm(path).shape[:2]


def depth_range(d: np.ndarray) -> tuple[float, float] | None:
    """A depth range for a cam whose line 11 is empty (the release writes '0 0 0 0'), from its map:
    the 0.5..99.5 % quantiles of the estimates, widened by 10 %. None when the map is empty."""
    v = d[d > 0]
    if v.size < 16:
        return None
    lo, hi = np.percentile(v, [0.5, 99.5])
    return float(lo) * 0.9, float(hi) * 1.1


# ----------------------------------------------------------------------------------------- import
def run(ws: Workspace, found: Found, missing: list[int], force: bool = False) -> StageResult:
    """Record ``found`` as the depth stage of ``ws`` (after its sfm stage): WS/depth/XXXXXXXX.pfm and
    WS/confidence/ (+ previews), manifest with the source. Cached when maps and cameras are unchanged."""
    from .import_scene import fingerprint  # the cameras' content hash (module level would be circular)

    sfm_key = ws.require_key("sfm", f"import the scene's cameras first (`gomvs import SCENE -w {ws.root}`)")
    files = found.files()
    options = {"source": "import", "layout": found.layout, "kind": found.kind, "allow_missing": bool(missing),
               "inputs": fingerprint(files, _common_root(files))}
    views = sorted(found.depth)
    # Per view, as `gomvs depth` records it: a later `gomvs depth --views` merges into these maps.
    run = ws.begin("depth", options, {"sfm": sfm_key}, force, views=views)
    if run is None:
        return ws.hit("depth")
    size = None
    todo = run.pending(views, lambda v: [f"depth/{view_name(v)}.pfm"])
    for v in log.track(todo, f"importing {found.layout} depth maps"):
        name = view_name(v)
        d = read_depth(found.depth[v])
        size = size or [d.shape[1], d.shape[0]]
        preview.depth_png(run.out("depth", f"{name}.png"), d)
        for src, dst in [(found.conf.get(v), name), *zip(found.stages.get(v, []), (f"{name}_{k}" for k in (1, 2, 3)))]:
            if src is None:
                continue
            c = np.clip(np.nan_to_num(read_pfm(src), nan=0.0), 0.0, 1.0)
            write_pfm(run.out("confidence", f"{dst}.pfm"), c)
            preview.confidence_png(run.out("confidence", f"{dst}.png"), c)
        write_pfm(run.out("depth", f"{name}.pfm"), d)  # last: its presence marks the view done
    return run.commit({"skipped_views": missing, "method": f"import ({found.layout})",
                       "source": {"layout": found.layout, "folder": str(found.root), "kind": found.kind,
                                  "confidence": len(found.conf), "stage_confidences": len(found.stages)},
                       "depth_size": size, "fusion_conf_thresh": IMPORT_FUSION_CONF})


def _common_root(files: list[Path]) -> Path:
    return Path(os.path.commonpath([str(p.parent) for p in files]))
