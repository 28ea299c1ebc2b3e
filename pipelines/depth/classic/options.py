"""Options of the training-free method (`ClassicConf`, recorded in the depth manifest)."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

from pipelines.errors import GomvsError


@dataclass
class ClassicConf:
    """Options of the training-free method (all recorded in the depth manifest)."""

    factors: tuple[int, ...] = (4, 2, 1)
    """Downsampling factor of each cascade stage (powers of two, coarse to fine)."""
    ndepths: tuple[int, ...] = (48, 10, 5)
    """Hypotheses per stage. Stage 1 spans the whole range uniformly in 1/depth."""
    range_steps: tuple[float, ...] = (2.0, 1.5)
    """Half-range of stage s >= 2, in units of stage s-1's hypothesis step at that pixel."""
    windows: tuple[int, ...] = (5, 5, 5)
    """ZNCC window side (pixels at the stage's resolution)."""
    dilations: tuple[tuple[int, ...], ...] = ((1, 2, 4), (1, 2, 4), (1,))
    """GCP aggregation passes per stage: one 3x3 pass per dilation (support grows to ~2*sum+1)."""
    gcp: bool = True
    """Propagate neighbours' costs along their local planes; False = fronto-parallel (ablation)."""
    topk: int = 2
    """Average the k best source views per pixel and hypothesis (occlusion robustness)."""
    sources: int = 4
    """Source views per reference (pair.txt's best first) the depth stage gives the method when
    --num-views is not set (4: the network's official 5 views, the samples before this option).
    Pass 1 sweeps only the best `sweep_sources` of them; pass 2 (candidates from their pass-1
    depths, votes, PatchMatch's view selection) uses all, so surface the best few miss can be
    found from another view. Not the default: extra views that do not see a pixel's surface cost
    accuracy there in pass 2 (ZNCC best-k, splatted candidates, votes), and that loss outweighs the
    gain on some looks. At 640x480, 16 views, sources 4 -> 8 (F@1/2/5, P@2, pixels within 1 %,
    median): development room hard 8521 0.560/0.710/0.831, 0.972, 0.757, 0.241 % ->
    0.582/0.721/0.837, 0.977, 0.772, 0.199 % (6: 0.574/0.716/0.835); street hard 8511
    0.416/0.583/0.725, 0.889, 0.704, 0.421 % -> 0.453/0.604/0.735, 0.902, 0.749, 0.319 %; object
    hard 8501 0.619/0.720/0.829, 0.991, 0.692 -> 0.623/0.718/0.819, 0.991, 0.712 (6:
    0.621/0.719/0.827). But the `walls` room of test_classic_planar (320x240, 8 views, where views
    5-7 see almost nothing of the reference) 0.485 / 1.22 % / F 0.451/0.568/0.665 -> 0.455 /
    2.17 % / 0.430/0.537/0.624 (6: 0.468 / 1.64 %); DTU scan 24 at 800x600 mask precision /
    coverage 0.967 / 0.957 -> 0.965 / 0.961, peak 708 -> 1265 MB; HoloLens (20 frames, 540x360) confident
    0.458 -> 0.667, median 3.00 -> 3.45 %, within 5 % 0.644 -> 0.621.
    Pass 2 costs ~0.4 CPU-s more per added source at 640x480."""
    sweep_sources: int = 4
    """Pass 1 (the sweep) uses the best this many of the sample's sources (0 = all). With 6 sources,
    sweeping all of them on room hard 8521 lost more where the extra views do not see the surface
    than it gained where they do (F@2 0.710 -> 0.703, pixels within 1 % 0.757 -> 0.750, against
    0.716 / 0.764 when only pass 2 gets them)."""
    extra_margin: float = 0.0
    """Pass 2: the candidate a source past the best `sweep_sources` proposes (its splatted pass-1 depth)
    wins only where its score (ZNCC + geo_weight per agreeing source) beats the others' by this
    much. 0 = all candidates alike (the method before). With sources=8 and extra_vis "confirm",
    0.3 against sources=4 (development seeds, 640x480, 16 views, pass 3 on; F@1/2/5, GT pixels
    within 1 %): room hard 8521 0.571/0.722/0.846, 0.757 -> 0.593/0.736/0.855, 0.778 (sources=8
    alone 0.594/0.733/0.849, 0.772; margin 0.15 0.594/0.736/0.853, 0.778); street hard 8511
    0.440/0.600/0.741, 0.704 -> 0.470/0.616/0.748, 0.747 (alone 0.474/0.618/0.747, 0.749); object
    hard 8501 0.636/0.737/0.841, 0.692 -> 0.647/0.743/0.843, 0.717 (alone 0.638/0.732/0.828,
    0.712). The `walls` room (test_classic_planar's, 320x240, 8 views), within 1 % / median:
    sources=4 0.485 / 1.22 %, sources=8 0.455 / 2.17 %, + confirm 0.464 / 1.83 %, + margin 0.15
    0.470 / 1.62 %, + margin 0.3 0.478 / 1.37 %. Pass 2 + 3 cost ~2 CPU-s more per view than with
    4 sources (load 12). Not the default: DTU scan 24 800x600 mask precision / coverage 0.966 / 0.961
    -> 0.965 / 0.965 at 694 -> 1373 MB; HoloLens confident 0.593 -> 0.753 but median 3.02 -> 3.39 %,
    within 5 % 0.651 -> 0.628; held-out scenes unmeasured."""
    extra_vis: str = "all"
    """Pass 2, sources past the best `sweep_sources`: "all" = they score every candidate and every
    PatchMatch plane like the sweep's (the method before); "confirm" = only where their own pass-1
    depth confirms it (the candidate within geo_px and geo_rel, PatchMatch's start depth within
    geo_px at a pixel within extra_reach): a view that sees another surface there, or whose sweep
    failed there, stays out. Measured at sources=8 (the figures are under extra_margin)."""
    extra_reach: int = 3
    """extra_vis "confirm": PatchMatch lets a later source score a pixel where it confirms the start
    depth within this many PatchMatch pixels (planes propagate into a hole the sweep left; at the
    hole's pixels themselves the start depth is wrong and confirmed by nobody). 0 = at the pixel only."""
    var_floor: float = 1e-4
    """Variance floor of ZNCC (intensities in [0,1]); patches flatter than ~sqrt of it score ~0."""
    var_floor_sigma: float = 1.0
    """> 0: the floor is min(var_floor, (this x sigma)^2), sigma the reference image's own noise
    (geometric.noise_sigma, at least 8-bit quantisation's 0.0011), so a clean image matches texture
    far under 0.01 of std that a noisy one could not (near-uniform walls and ground) and a noisy one
    keeps var_floor. Caveat: JPEG smooths the noise that noise_sigma measures (the `hard-photo` look:
    0.0029 read where the sensor's is 0.018-0.025), so on JPEG photos the floor falls far below their
    real noise; the held-out hard-photo scenes did not get worse (street F@2 0.184 -> 0.196), but that
    is the measured evidence, not this mechanism. 0 = var_floor alone (the method before). Against 0, at 640x480, 16 views, look
    hard, F@1/2/5, P@2, GT pixels within 1 %, median error: held-out object 10150 0.919/0.958/0.983,
    0.983, 0.942, 0.058 % -> 0.927/0.963/0.985, 0.986, 0.944, 0.045 %; street 10160
    0.424/0.557/0.692, 0.871, 0.697, 0.319 % -> 0.503/0.633/0.751, 0.909, 0.781, 0.178 %; room 10170
    0.581/0.742/0.862, 0.974, 0.691, 0.270 % -> 0.731/0.855/0.933, 0.981, 0.832, 0.134 %
    (development street 10100 / room 10110 with a fixed var_floor 1e-5 and 1e-6: F@2 0.662 ->
    0.707 / 0.727, 0.501 -> 0.620 / 0.747). DTU scan 24 800x600 mask precision / coverage (sigma
    0.006-0.010: floor 4e-5-1e-4) 0.966 / 0.961 -> 0.966 / 0.964; HoloLens (sigma ~0.002) confident
    0.593 -> 0.633, median 3.02 -> 2.92 %, within 5 % 0.651 -> 0.661."""
    edge_gamma: float = 0.08
    """Edge-aware aggregation weight exp(-|dI| / gamma) (intensity units)."""
    tau: float = 0.05
    """Softmax temperature of the stage-1 uniqueness (ZNCC units)."""
    ncc_lo: float = 0.2
    """Aggregated ZNCC at or below this gives confidence 0; ramps linearly to 1 at ncc_hi."""
    ncc_hi: float = 0.7
    """Aggregated ZNCC at or above this gives full photometric confidence."""
    passes: int = 2
    """1 = photometric sweep only (the previous method, `--method classic-sweep`); 2 = then refine every
    view against its sources' pass-1 depths and make confidence geometric consistency (geometric.py)."""
    geo_px: float = 1.0
    """Pass 2: a source agrees when the forward-backward reprojection error is under this (pixels) ..."""
    geo_rel: float = 0.01
    """... and the depths differ by less than this fraction."""
    geo_weight: float = 0.2
    """Pass 2 candidate score: ZNCC + geo_weight per agreeing source (up to geo_views)."""
    geo_views: int = 2
    """Agreeing sources for full confidence (confidence = min(agreeing, geo_views) / geo_views)."""
    geo_pixel_vote: float = 0.5
    """Pass 2 confidence: a source whose round trip lands within geo_px pixels but not within geo_rel
    of depth counts this much of a vote (a strict one counts 1; geometric.vote_confidence). On a
    narrow video baseline 1 % of depth is under a pixel of parallax: two sources within a pixel then
    make a depth confident where one would need sub-pixel agreement. 0 = strict votes only."""
    geo_step: float = 0.0
    """Pass 2 local sweep: +-this fraction of the depth around the winning candidate (0 = none: on
    the development scene it changed no figure and costs a third of pass 2)."""
    planar: bool = True
    """Pass 2: complete the pixels no source agrees with from planes through the confident ones
    (planar.py, ACMP-style), where the plane is photometrically no worse than the current depth."""
    planar_cells: int = 40
    """Anchor cells along the image's shorter side (one confident anchor per cell)."""
    planar_edge: float = 0.25
    """Longest triangle side, as a share of the image's larger side (planar.plane_depth max_edge).
    0.6 gave the same figures on 6 development scenes but bridged a synthetic 2 m -> 6 m step
    (tests/depth/test_classic_planar.py) that 0.25 leaves open."""
    planar_window: int = 9
    """ZNCC window comparing the plane's depth with the current one (wider than the sweep's:
    weak texture needs more pixels to say anything)."""
    planar_margin: float = 0.05
    """The plane wins where its ZNCC is at least the current depth's minus this."""
    planar_conf: float = 0.0
    """Confidence of a plane depth no source agrees with. 0: confidence keeps meaning "a source
    agrees" (a plane a source confirms gets the geometric confidence). On 6 development scenes
    0.5 raised the confident coverage 0.74 -> 0.84 but changed no fused F-score (fusion's
    multi-view check drops them), so the honest 0 is the default."""
    flat_votes: int = 3
    """Pass 2: a pixel whose reference window is flatter than the image's noise (geometric.flat_windows)
    gets confidence only where at least this many views (the reference's pass-1 depth among them)
    confirm its depth strictly (within geo_px and geo_rel; in planar completion, where the candidate is
    a plane's depth and not the pixel's own, source views only); 0 = never (the rule before). Clipped
    pixels never get any. Against 0, at 640x480 with 16 views, F@1/2/5 and P@2: street hard 8511
    0.393/0.562/0.718, 0.903 -> 0.416/0.583/0.725, 0.889 (2: 0.424/0.587/0.729, 0.868);
    object hard 8501 0.614/0.717/0.826, 0.992 -> 0.619/0.720/0.829, 0.991 (2: 0.624/0.726/0.833,
    0.987); room hard 8521 (2: +0.001-0.003, 0.972 both) and street plain 8510 (2: identical)
    unchanged. DTU scan 24 at 400x300, mask precision / coverage
    0.957/0.958 -> 0.959/0.962 (2: 0.958/0.964): the clipped-pixel rule now keeps the saturated
    background out, which the flat rule first did."""
    recount: str = "max"
    """Pass 3 (recount.py): after pass 2 of every view, recount each view's confidence against its
    recount_views neighbours' final depth maps (ACMM's geometric pass; the depth is unchanged).
    "max" keeps the larger of pass 2's and the recounted confidence, "replace" the recount alone,
    "off" = no third pass (the method before it). "max" against "off" (8 neighbours, 2 votes within
    1 px and 2 % of depth; in-memory fusion of the same maps, `python benchmarks/bench_mvs.py`'s rules):
    HoloLens video confident 0.457 -> 0.593, median error 3.00 -> 3.02 %, within 5 % 0.644 -> 0.651
    (frames 13-19: 0.544 / 1.48 % / 0.866 -> 0.707 / 1.60 % / 0.861); DTU scan 24 at 800x600 mask
    precision / coverage 0.967 / 0.957 -> 0.966 / 0.961; development scenes at 640x480, F@1/2/5 and
    P@2: object hard 8501 0.619/0.720/0.829, 0.991 -> 0.636/0.737/0.841, 0.987; object hard 8600
    0.745/0.844/0.920, 0.983 -> 0.751/0.849/0.923, 0.976; street hard 8511 0.416/0.583/0.725, 0.889
    -> 0.440/0.600/0.741, 0.836 (at the issue's scale P@2 0.997 -> 0.994); street hard 8610
    0.354/0.525/0.714, 0.853 -> 0.388/0.562/0.743, 0.822 (0.994 -> 0.988); room hard 8620
    0.590/0.778/0.899, 0.969 -> 0.615/0.797/0.905, 0.966. "replace" was more accurate
    on the video but lost F (object hard 8501 F@1 0.611, street hard 8511 0.420, F@5 0.672)."""
    recount_views: int = 8
    """Pass 3: the reference's best pair.txt views whose final maps vote."""
    recount_px: float = 1.0
    """Pass 3: a neighbour votes when the round trip lands within this many pixels ..."""
    recount_rel: float = 0.02
    """... and within this fraction of depth (a vote within the pixels only counts recount_pixel_vote).
    On a wide baseline 1 px is well under 1 % of depth and this changes nothing (object hard 8600: the
    same figures at 0.01, 0.02, 0.03); on the HoloLens video, confident / median / within 5 %: 0.01
    0.519 / 2.92 % / 0.655, 0.02 0.593 / 3.02 % / 0.651, 0.03 0.646 / 3.17 % / 0.641, no depth test
    (pixels only) 0.766 / 3.67 % / 0.597."""
    recount_pixel_vote: float = 0.0
    """Pass 3: weight of a vote within recount_px but not recount_rel (pass 2's geo_pixel_vote; here
    0: eight neighbours give enough strict votes)."""
    recount_need: int = 3
    """Pass 3: votes for full confidence (confidence = min(votes, need) / need, as pass 2's), so with
    fusion's threshold 0.4 two votes make a depth confident, as one of pass 2's (need 2) does."""
    refine: bool = True
    """Pass 2 ends with ACMM-style PatchMatch refinement (patchmatch.py): slanted windows, checkerboard
    propagation, view selection, perturbation. False = the method before it (ablation)."""
    pm_iters: int = 1
    """PatchMatch iterations (each updates both checkerboard colours once). 2 undoes more of the sweep's
    fronto-parallel error on grazing surfaces where PatchMatch runs at full resolution: development
    room hard 10200 at 320x240 (16 views), GT pixels 70-80 degrees from the ray median error 5.8 ->
    3.3 %, fused P@2 0.940 -> 0.951 (F 0.247/0.383/0.520 -> 0.245/0.376/0.506); street hard 10210 F
    0.209/0.393/0.601 -> 0.227/0.422/0.625, P@2 0.730 -> 0.763; +0.6 CPU-s per view. Not the default:
    at 640x480 (PatchMatch at 1/2) held-out street hard 10280 F 0.504/0.632/0.737 -> 0.510/0.638/0.739,
    P@2 0.938 -> 0.942, GT pixels within 1 % 0.770 -> 0.763; room hard 10290 F 0.547/0.735/0.867 ->
    0.542/0.720/0.843, P@2 0.949 -> 0.955, within 1 % 0.608 -> 0.583; +0.7-1.0 CPU-s per view."""
    pm_factor: int = 0
    """PatchMatch resolution 1/pm_factor (a power of two; 1 = full). 0 = the finest whose image has at
    most pm_pixels pixels (its cost grows with the pixels: ~2.3 us per pixel and candidate on one
    core of this box). Above 1, its planes are carried to the full-res rays and kept where the
    sweep's full-res window scores them no worse (pm_check)."""
    pm_pixels: int = 120_000
    """Pixel budget of the automatic pm_factor: 320x240 and 400x300 run at full resolution, 640x480,
    540x360 and 800x600 at 1/2, 1152x864 at 1/4. 30k (1/4 at 640x480) gave, on two development scenes
    at 640x480 (object and street, look hard), F@1 0.423 -> 0.443, P@2 0.939 -> 0.952, pixels within
    1 % 0.673 -> 0.687 for ~0.8 CPU-s more per view. 80k (1/4 at 800x600) left DTU scan 24's
    800x600 mask coverage at 0.931 (precision 0.972); 120k gives 0.956 (0.967), affordable since
    the C kernels (`bench_mvs.py --no-synth --real dtu --methods 'classic;classic:pm_pixels=80000'`)."""
    pm_check: bool = False
    """pm_factor > 1: keep a carried plane only where its full-res ZNCC is >= the current depth's
    minus pm_margin. Off: the fronto-parallel 5x5 window prefers the sweep's depth on slanted
    surfaces, and those pixels then disagree with the neighbouring views' planes in fusion. At 80k,
    on two development scenes at 640x480 (room plain, object hard), turning it off gave F
    0.549/0.706/0.819 -> 0.651/0.811/0.911 and 0.586/0.670/0.773 -> 0.613/0.715/0.830 (P@2 0.990
    -> 0.990 and 0.997 -> 0.992), and skips a full-res photometric pass."""
    pm_margin: float = 0.0
    """See pm_check."""
    pm_window: int = 5
    """Slanted window: pm_window x pm_window samples (7 with pm_iters 2: development room / street hard
    at 320x240 F@1 0.247 -> 0.275 / 0.209 -> 0.241, P@2 0.940 -> 0.958 / 0.730 -> 0.760, 2.1x the
    CPU; at 640x480, where the window's 13 PatchMatch pixels span 26 image pixels, held-out street hard
    10250 lost: F 0.316/0.485/0.667 -> 0.305/0.461/0.643, P@2 0.721 -> 0.685) ..."""
    pm_stride: int = 2
    """... pm_stride pixels apart (ACMM samples every other pixel of its window)."""
    pm_sigma_color: float = 0.05
    """Bilateral window weight exp(-dI^2 / 2 sigma^2) (intensity units; spatial sigma = half the extent)."""
    pm_reach: int = 7
    """Propagation: per direction the best of the other colour's pixels at distances 1, 3, .. reach."""
    pm_perturb: int = 2
    """Refinement candidates per iteration, in this order: perturbed depth, perturbed normal, both,
    random plane nearby (fewer = faster)."""
    pm_good: float = 0.8
    """View selection: a source matches a candidate well below this cost (1 - ZNCC) ..."""
    pm_bad: float = 1.2
    """... and badly above this one."""
    pm_beta: float = 0.3
    """View selection likelihood exp(-c^2 / 2 beta^2)."""
    pm_view_gap: float = 0.0
    """> 0: after the view selection, a source whose best candidate plane costs more than this above the
    best source's best gets weight 0 at that pixel (patchmatch._within_gap): on grazing surfaces
    many pixels are seen whole by one source only, and a mean with the sources that do not see
    them has its minimum off the surface. 0 = off (the method before). Measured with GT: room
    hard 11200 at 640x480, the cost's minimum along the ray with the TRUE plane (PatchMatch at 1/2)
    is within 1 % for 0.595 (55-70 deg) / 0.496 (70-80 deg) of the pixels as the mean of the best two
    sources, 0.684 / 0.581 with this rule at 0.1; masking the window samples that leave a source's
    frame (0.483 at 70-80) or that its GT depth hides (0.421) does not help, nor does pre-blurring
    the sources (320x240: 0.346 -> 0.311 at 70-80 deg with sigma 0.7)."""
    pm_depth_range: float = 0.02
    """Refinement: depth perturbed by up to +-this fraction (halved every iteration) ..."""
    pm_normal_range: float = 15.0
    """... and the normal tilted by up to this many degrees (halved every iteration)."""
    pm_random_range: float = 0.05
    """The random candidate: depth within +-this fraction, normal within 60 degrees."""
    pm_max_cost: float = 2.0
    """PatchMatch: a pixel whose final plane's cost (1 - view-weighted ZNCC of its slanted window, in
    [0, 2]) is above this gets no depth (0), so it neither fuses nor votes in pass 3. Such a pixel has
    no photometric support of its own: its depth came from the sweep's coarse stages, the planes or a
    source's splat, and the views that "confirm" it share that prior (the fused cloud's wrong patches
    that every view agrees on). At pm_factor > 1 it judges only pixels that took a carried plane (not
    those pm_check kept at pass 2's depth). 2.0 = off (the method before). Not the default: on
    development room hard 10200 (320x240, 16 views) 0.9 raised P@2 0.940 -> 0.952 but lost F
    0.247/0.383/0.520 -> 0.239/0.359/0.472 and GT pixels within 1 % 0.353 -> 0.290 (a third of the
    pixels it drops were right: their windows are weak, not wrong). For a precision-first cloud (a mesh
    that must not hallucinate)."""
    pm_geo: float = 0.0
    """Geometric term (ACMM): + this x the forward-backward reprojection error (pixels, capped) against
    the sources' pass-1 depths; 0 = photometric only."""
    pm_geo_cap: float = 3.0
    """Cap of the reprojection error in the geometric term (pixels)."""
    fusion_threshold: float | None = None
    """Confidence threshold fusion defaults to (None: 0.3 for the photometric confidence of passes=1,
    0.4 for the geometric one of passes=2, i.e. at least one agreeing source of two)."""
    threads: int = 1
    """torch intra-op threads while `predict` runs (0 = leave torch's setting). The method is many
    small memory-bound ops: on the shared 2-core box 1 thread ran a view in ~3 s where 2 threads
    took ~20 s (thread spinning under contention; remeasured at load 29, 640x480, 4 sources: pass 1
    3.6 CPU-s / 13 s wall with 1 thread, 21.8 CPU-s / 131 s wall with 2). Both cores: `--workers 2`
    (one thread each). Restored afterwards."""

    @property
    def fusion_thresh(self) -> float:
        if self.fusion_threshold is not None:
            return self.fusion_threshold
        return 0.3 if self.passes == 1 else 0.4

    def __post_init__(self):
        n = len(self.factors)
        if not (len(self.ndepths) == len(self.windows) == len(self.dilations) == n
                and len(self.range_steps) == n - 1):
            raise GomvsError("classic depth: factors, ndepths, windows, dilations need one entry per "
                             "stage and range_steps one fewer; fix the method options")
        if any(f < 1 or f & (f - 1) for f in self.factors) or list(self.factors) != sorted(self.factors, reverse=True):
            raise GomvsError("classic depth: stage factors must be decreasing powers of two, e.g. 4,2,1")
        if any(d < 3 for d in self.ndepths):
            raise GomvsError("classic depth: every stage needs at least 3 hypotheses")
        if self.passes not in (1, 2) or self.geo_views < 1:
            raise GomvsError("classic depth: passes must be 1 or 2 and geo_views at least 1")
        if self.recount not in ("off", "max", "replace") or self.recount_views < 1 or self.recount_need < 1:
            raise GomvsError("classic depth: recount must be off, max or replace, recount_views and recount_need "
                             "at least 1")
        if self.extra_vis not in ("all", "confirm") or self.extra_reach < 0:
            raise GomvsError("classic depth: extra_vis must be all or confirm, extra_reach at least 0")
        if self.sources < 1 or self.sweep_sources < 0:
            raise GomvsError("classic depth: sources must be at least 1 and sweep_sources at least 0")
        if not 0.0 <= self.pm_max_cost:  # also NaN; a negative value would drop every refined pixel
            raise GomvsError("classic depth: pm_max_cost must be at least 0 (2 = off)")
        if not 0.0 <= self.pm_view_gap:  # also NaN, which would zero every view's weight
            raise GomvsError("classic depth: pm_view_gap must be at least 0 (0 = off)")

    @classmethod
    def checked(cls, options: dict | None) -> "ClassicConf":
        """from_options for options a user typed (`--option NAME=VALUE`): an unknown name, a value of
        the wrong type or shape, or a rule of the method broken is one line (GomvsError), not an error
        deep inside the method (the dataclass itself checks no types)."""
        options = dict(options or {})
        default = cls()
        unknown = sorted(set(options) - set(default.__dataclass_fields__))
        if unknown:
            cls.from_options({k: None for k in unknown})  # its one line naming them and the known ones
        for key, value in options.items():
            now = getattr(default, key)
            want, number = type(now), (int,) if isinstance(now, int) else (int, float)
            nested = want is tuple and bool(now) and isinstance(now[0], tuple)
            ok = (isinstance(value, bool) if want is bool else
                  isinstance(value, number) and not isinstance(value, bool) if want in (int, float) else
                  isinstance(value, str) if want is str else
                  isinstance(value, (list, tuple)) and (not nested or all(isinstance(v, (list, tuple)) for v in value))
                  if want is tuple else True)
            if not ok:
                what = {"int": "an integer", "float": "a number", "bool": "true or false", "str": "a string",
                        "tuple": "a list of lists" if nested else "a list"}.get(want.__name__, want.__name__)
                raise GomvsError(f"--option {key}={value!r}: expected {what} (now {list(now) if nested else now!r})")
            if not _finite(value):  # JSON's NaN and Infinity parse as floats: maps without meaning, no error
                raise GomvsError(f"--option {key}={value!r}: expected a finite number")
        try:
            return cls.from_options(options)  # the method's own checks (one entry per stage ...)
        except (TypeError, ValueError) as e:
            raise GomvsError(f"--option: {e}") from None

    @classmethod
    def from_options(cls, options: dict | None) -> "ClassicConf":
        """Build from free-form method options (unknown keys are an error, lists become tuples)."""
        options = dict(options or {})
        names = {f.name for f in fields(cls)}
        bad = sorted(set(options) - names)
        if bad:
            raise GomvsError(f"classic depth: unknown method option(s) {', '.join(bad)}; "
                             f"known: {', '.join(sorted(names))}")
        for k, v in options.items():
            if isinstance(v, list):
                options[k] = tuple(tuple(x) if isinstance(x, list) else x for x in v)
        return cls(**options)


def conf_for(depth_conf) -> ClassicConf:
    """The ClassicConf of a depth-stage conf: `method_options`, and passes=1 for `classic-sweep`."""
    options = dict(getattr(depth_conf, "method_options", None) or {})
    if getattr(depth_conf, "method", None) == "classic-sweep":
        if options.get("passes", 1) != 1:
            raise GomvsError("--method classic-sweep is the one-pass method; drop the passes option")
        options["passes"] = 1
    return ClassicConf.from_options(options)


def _finite(value) -> bool:
    """No NaN or infinity in a number or in a (nested) list of them."""
    if isinstance(value, float):
        return math.isfinite(value)
    if isinstance(value, (list, tuple)):
        return all(_finite(v) for v in value)
    return True
