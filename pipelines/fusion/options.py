"""Options of the fuse stage: :class:`FuseConf`, the presets, and the auto rules by depth method.

The filters are the release's (shared/reference/gomvs.md 3.4-3.6), after a photometric filter on the
depth stage's confidences; ``FuseConf.method`` picks one:

- ``standard``  MVSNet / IterMVS check against each source view: reprojection error < ``reproj_px``
  and relative depth error < ``rel_depth``; kept with >= ``min_views`` consistent sources; depth
  averaged over the consistent views (ETH3D preset).
- ``dynamic``   D2HC-RMVSNet dynamic consistency as GoMVS's ``dynamic_fusion.py``: levels
  i = 2..10, pixel error < i/4, relative depth error < i/1300; kept if count at the loosest
  level >= ``min_views`` or count at any level i >= i; depth averaged over the views consistent
  at the loosest level (TNT preset, and the default). For the training-free methods' maps the
  default adds level 1 with one source (``dyn_two_view``), so surface seen by only two views
  survives when the two agree closely, and makes the depth levels parallax-aware (``dyn_depth_cap``;
  filters.level_index): on a narrow baseline a level's depth tolerance is what its pixel tolerance
  can resolve, not 1/1300. GoMVS and imported maps fuse by the release's rule (resolve_auto).
- ``o3d``       GeoMVSNet's DTU filter: a view (the reference itself included) is consistent when the
  3-D distance between the reference point and that view's point is < ``dist_3d``; kept with
  >= ``min_views`` consistent views; output point = mean of the consistent points (DTU preset).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from typing import Literal

from ..errors import GomvsError

# ---------------------------------------------------------------------------------------- config
# GoMVS dynamic_fusion.py per-scene photometric thresholds (t0, t1, t2), reference 3.5.
TNT_SCENES: dict[str, tuple[float, float, float]] = {
    "Family": (0.5, 0.5, 0.5), "Francis": (0.5, 0.8, 0.5), "Horse": (0.4, 0.3, 0.2),
    "Lighthouse": (0.6, 0.7, 0.6), "M60": (0.9, 0.7, 0.3), "Panther": (0.5, 0.9, 0.3),
    "Playground": (0.0, 0.9, 0.0), "Train": (0.7, 0.6, 0.6), "Auditorium": (0.0, 0.0, 0.0),
    "Ballroom": (0.2, 0.3, 0.3), "Courtroom": (0.0, 0.2, 0.2), "Museum": (0.3, 0.3, 0.3),
    "Palace": (0.3, 0.4, 0.4), "Temple": (0.3, 0.5, 0.5),
}


@dataclass
class FuseConf:
    """Options of `gomvs fuse`; every field is recorded in the stage manifest (except runtime ones)."""

    preset: str = "default"
    """Name of the preset these values came from (default, dtu, tnt, eth3d)."""
    method: Literal["standard", "dynamic", "o3d"] = "dynamic"
    """Geometric filter: standard reprojection check, dynamic consistency, or DTU 3-D distance."""
    conf_thresh: float | None = None
    """Photometric filter: keep pixels whose confidence (product of the stage confidences) > this.
    None = what the depth stage recorded for its method (GoMVS 0.03 as the release, classic 0.3)."""
    stage_conf_thresh: tuple[float, float, float] | None = None
    """Per-stage thresholds (t0, t1, t2) as in the release's table: conf_3 > t2, conf_1 > t1, conf_2 > t0.
    Replaces conf_thresh. Without per-stage files the product is tested against t0*t1*t2."""
    reproj_px: float = 1.0
    """standard: max forward-backward reprojection error in pixels."""
    rel_depth: float = 0.01
    """standard: max relative depth error |d' - d| / d."""
    min_views: int = 5
    """Views needed: standard = consistent sources; dynamic = sources consistent at the loosest level
    (thres_view); o3d = consistent views counting the reference itself (num_consist)."""
    dyn_pix_base: float = 0.25
    """dynamic: level i allows pixel error < i * this (release 1/4)."""
    dyn_depth_base: float = 1.0 / 1300.0
    """dynamic: level i allows relative depth error < i * this (release 1/1300)."""
    dyn_max_level: int = 10
    """dynamic: loosest level (release 10)."""
    dyn_two_view: bool | None = None
    """dynamic: also keep a pixel that one source confirms at level 1 (< dyn_pix_base px and
    dyn_depth_base), i.e. surface seen by only two views, which the release's rule (>= 2 sources
    from level 2 on) always drops. None = on for the training-free methods' depth (TRAINING_FREE,
    from the depth manifest), off for GoMVS and imported maps, which then fuse as the release does."""
    dyn_two_view_level: int = 1
    """dyn_two_view: one source confirms a point at this level, i.e. within level x dyn_pix_base pixels
    and level x the level's depth base (1: a quarter pixel, the rule so far). The training-free depth is
    seldom that close to the one other view on surface few views see (grazing ground, far facades);
    the release's rule asks two sources for 0.5 px, three for 0.75. 4 (one pixel, the depth stage's
    geo_px) on development streets 11300 / 11301 (640x480, 16 views, look hard): F@1/2/5
    0.535/0.669/0.793 -> 0.558/0.702/0.818 and 0.575/0.703/0.814 -> 0.598/0.730/0.835, P@2 0.902 ->
    0.893 and 0.961 -> 0.955; held-out street / room / object hard 11360 / 11370 / 11350 F@1 +0.019 /
    +0.031 / +0.018 for P@2 -0.005 / -0.009 / -0.004. Not the default: HoloLens fused within 5 % 0.869 ->
    0.810 (median 1.23 -> 1.43 %), DTU mask precision 0.966 -> 0.963, hard-photo object P@2 0.904 ->
    0.864 (docs/history/depth.md, session 10); at depth edges a bilinear source depth lets a few outliers
    through (0.15 % of those of tests/fusion's two-view scene, none at 1)."""
    dyn_see_through: float = 0.02
    """dyn_two_view: a point one source confirms is still dropped when another source's depth at it lies
    more than this (relative) beyond it, i.e. that source sees through it (speckle on dark backgrounds)."""
    dyn_depth_cap: float | None = None
    """dynamic, parallax-aware: a level's relative depth tolerance per unit level is the depth change
    that moves the point dyn_pix_base pixels in the source, within [dyn_depth_base, this]; so narrow
    baselines (video) are not held to a depth agreement they cannot resolve. <= dyn_depth_base: the
    release's fixed dyn_depth_base (the tnt preset). None = 0.002 for the training-free methods'
    depth, the release's levels for GoMVS and imported maps (FOR_TRAINING_FREE)."""
    dist_3d: float = 0.2
    """o3d: max 3-D distance between the reference point and another view's point (scene units; DTU mm)."""
    o3d_views: Literal["all", "pairs"] = "all"
    """o3d: test against every view (the release) or only the pair.txt sources plus the view itself."""
    o3d_release_sampling: bool = False
    """o3d: reproduce GeoMVSNet's half-pixel grid_sample slip (for comparisons with the release only)."""
    max_sources: int | None = None
    """Use at most this many pair.txt sources per view (None = all)."""
    views: tuple[int, ...] | None = None
    """Reference views to fuse (None = every view with a depth map); sources are always all views."""
    normals: Literal["auto", "depth"] = "auto"
    """auto = from the normal maps in WS/normals when present, else from depth; depth = always from depth."""
    extras: bool = True
    """Write per-point 'views' (consistent views incl. the reference) and 'confidence' PLY properties."""
    device: str = field(default="auto", metadata={"runtime": True})
    """auto (CUDA when available), cpu or cuda. Does not change results beyond rounding."""
    cache_mb: int = field(default=1500, metadata={"runtime": True})
    """Memory for cached views; with enough for the pair graph's working set each view is read once."""
    threads: int = field(default=1, metadata={"runtime": True})
    """torch CPU threads. The filters are memory-bound elementwise passes: a second thread gains
    little, and on a loaded machine OpenMP barriers made every op ~20 ms instead of ~0.3 ms."""

    def options(self) -> dict:
        """Effective options for the manifest / cache key (runtime-only fields left out)."""
        skip = {f for f, v in self.__dataclass_fields__.items() if v.metadata.get("runtime")}
        skip |= {k for k, old in ADDED_FIELDS.items() if getattr(self, k) == old}
        return {k: v for k, v in asdict(self).items() if k not in skip}

    def __post_init__(self) -> None:
        # 0 would turn the one-source rule off silently; past dyn_max_level it would count sources
        # consistent at no level, keeping every point one source sees (review 10, item 21)
        if not 1 <= self.dyn_two_view_level <= self.dyn_max_level:
            raise GomvsError(f"fusion options: dyn_two_view_level must be 1..dyn_max_level ({self.dyn_max_level})")


# What the options left at None become, by the depth manifest's method. The training-free methods'
# maps get the two rules the release lacks: dyn_two_view (on 7 held-out 640x480 scenes F rose at 1, 2
# and 5 cm on every one, street 0.55 -> 0.63 at 1 cm, for at most 0.026 of precision at 2 cm; DTU
# scan 24 mask coverage 0.946 -> 0.960) and parallax-aware levels (README, Fusion). GoMVS and imported
# maps (and fuse_arrays, which has no manifest) fuse exactly as the release does.
TRAINING_FREE = ("classic", "classic-sweep")
FOR_TRAINING_FREE = dict(dyn_two_view=True, dyn_depth_cap=0.002)
FOR_RELEASE = dict(dyn_two_view=False, dyn_depth_cap=0.0)
# Fields added after the fuse key's first format, each with the value that fuses as keys without it did:
# left out of the key at that value, so adding the field does not re-key every cached cloud.
ADDED_FIELDS = {"dyn_two_view_level": 1}


def resolve_auto(conf: FuseConf, depth_method: str | None) -> FuseConf:
    """The FuseConf with its None (auto) options filled in for maps of ``depth_method``."""
    fill = FOR_TRAINING_FREE if depth_method in TRAINING_FREE else FOR_RELEASE
    return replace(conf, **{k: v for k, v in fill.items() if getattr(conf, k) is None})


# Product-confidence threshold when the depth stage recorded none: the release's 0.03 (gomvs.md 3.4).
DEFAULT_CONF = 0.03

PRESETS: dict[str, dict] = {
    # Generic photos: dynamic consistency with a lenient product threshold.
    "default": dict(method="dynamic", conf_thresh=None, min_views=5),
    # GoMVS test_dtu.sh: --filter_method o3d (prob 0.03 on the product, 0.2 mm, 3 incl. self, all views).
    "dtu": dict(method="o3d", conf_thresh=0.03, dist_3d=0.2, min_views=3, o3d_views="all"),
    # GoMVS dynamic_fusion.sh: thres_view 5, per-stage thresholds (the release's DTU row when no scene given).
    "tnt": dict(method="dynamic", stage_conf_thresh=(0.3, 0.3, 0.3), min_views=5, dyn_depth_cap=0.0),
    # IterMVS eval_eth.sh: 1 px, 1 %, photo 0.3, 2 consistent views (most test scenes).
    "eth3d": dict(method="standard", conf_thresh=0.3, reproj_px=1.0, rel_depth=0.01, min_views=2),
}


def make_conf(preset: str = "default", scene: str | None = None, **overrides) -> FuseConf:
    """A preset's FuseConf with overrides (None values ignored); ``scene`` picks a TNT table row."""
    if preset not in PRESETS:
        raise GomvsError(f"unknown fusion preset '{preset}'; choose one of {', '.join(PRESETS)}")
    values = dict(PRESETS[preset], preset=preset)
    if scene is not None:
        if scene not in TNT_SCENES:
            raise GomvsError(f"unknown Tanks and Temples scene '{scene}'; known: {', '.join(TNT_SCENES)}")
        values["stage_conf_thresh"] = TNT_SCENES[scene]
    values.update({k: v for k, v in overrides.items() if v is not None})
    if overrides.get("conf_thresh") is not None and overrides.get("stage_conf_thresh") is None:
        values["stage_conf_thresh"] = None  # an explicit product threshold replaces a preset's per-stage one
    try:
        return FuseConf(**values)
    except TypeError as e:
        raise GomvsError(f"fusion options: {e}") from None


__all__ = ["DEFAULT_CONF", "FOR_RELEASE", "FOR_TRAINING_FREE", "FuseConf", "PRESETS", "TNT_SCENES", "make_conf",
           "resolve_auto"]
