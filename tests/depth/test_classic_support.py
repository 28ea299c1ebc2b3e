"""Pass 2's photometric-support gate (ClassicConf.pm_max_cost): a pixel whose final PatchMatch plane
no slanted window supports gets no depth, so it neither fuses nor votes. On analytic planes with
exact GT (tests/planes.py), started from the exact depth, 8-bit images: the untextured disc loses its
depth, the textured plane around it keeps it."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from planes import look_at, render_planes  # tests/planes.py

from pipelines.depth.classic import ClassicConf, mvs

W, H = 160, 120


@pytest.fixture(scope="module")
def disc_scene():
    """A fronto-parallel plane at 4 units with an untextured disc (radius 0.6) in its middle, 5 views."""
    f = 0.9 * W
    K = np.array([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1.0]])
    xs = np.linspace(-0.5, 0.5, 5)
    order = [2, 0, 1, 3, 4]
    Es = [look_at([xs[i], 0.05 * (i % 2), 0.0], [0.0, 0.0, 4.0]) for i in order]
    n = np.array([0.0, 0.0, -1.0])
    imgs, depth, flat = render_planes([(n, n @ np.array([0.0, 0.0, 4.0]))], K, Es, (W, H), seed=3,
                                      textureless_disc=(np.array([0.0, 0.0, 4.0]), 0.6))
    imgs = np.round(imgs * 255) / 255  # 8-bit, as real images are: the image-noise floor reads their noise
    sample = {"imgs": torch.tensor(imgs, dtype=torch.float32),
              "extrinsics": torch.tensor(np.stack(Es), dtype=torch.float32),
              "intrinsics": torch.tensor(np.repeat(K[None], 5, 0), dtype=torch.float32),
              "depth_range": (2.0, 8.0)}
    return sample, torch.tensor(depth), flat[0]


def _run(disc_scene, **opts):
    sample, depth, _ = disc_scene
    conf = ClassicConf(planar=False, **opts)
    return mvs.refine(sample, depth[0], [depth[j] for j in range(1, 5)], conf)["depth"].numpy()


# the default ZNCC floor (relative to the image's noise) and the fixed one (var_floor_sigma 0)
@pytest.mark.parametrize("floor", [{}, {"var_floor_sigma": 0.0}], ids=["noise_floor", "fixed_floor"])
@pytest.mark.parametrize("pm_factor", [1, 2])
def test_unsupported_pixels_lose_their_depth_and_textured_ones_keep_it(disc_scene, pm_factor, floor):
    _, depth, flat = disc_scene
    gt = depth[0].numpy()
    from scipy.ndimage import binary_dilation, binary_erosion

    # where no window of PatchMatch reaches texture
    inner = binary_erosion(flat, iterations=5 * pm_factor + 2)
    texture = ~binary_dilation(flat, iterations=6) & (gt > 0)
    texture[:8], texture[-8:], texture[:, :8], texture[:, -8:] = False, False, False, False
    off = _run(disc_scene, pm_factor=pm_factor, **floor)
    on = _run(disc_scene, pm_factor=pm_factor, pm_max_cost=0.9, **floor)
    assert (off[inner] > 0).mean() > 0.95  # without the gate the disc keeps the depth it was given
    # measured 0.99 / 0.996 at 1/1 and 0.945 at 1/2 under the fixed floor; 0.82 at 1/2 under the noise
    # floor (8-bit flat windows at half resolution keep a cost just under 0.9 there)
    assert (on[inner] == 0).mean() > (0.75 if pm_factor == 2 and not floor else 0.9)
    kept = on[texture]
    assert (kept > 0).mean() > 0.97
    assert (np.abs(kept[kept > 0] - gt[texture][kept > 0]) < 0.01 * gt[texture][kept > 0]).mean() > 0.97
    assert np.array_equal(on[texture & (on > 0)], off[texture & (on > 0)])  # the gate only removes


def test_the_gate_leaves_pixels_whose_carried_plane_pm_check_rejected(disc_scene):
    """At pm_factor 2 with pm_check, a pixel whose carried plane the full-res check rejected keeps
    pass 2's depth: the low-res cost scored the rejected plane, not that depth."""
    unchecked = _run(disc_scene, pm_factor=2)
    checked = _run(disc_scene, pm_factor=2, pm_check=True)
    rejected = checked != unchecked  # carried without the check, pass 2's depth with it
    gated = _run(disc_scene, pm_factor=2, pm_check=True, pm_max_cost=0.9)
    assert rejected.sum() > 200 and np.array_equal(gated[rejected], checked[rejected])
    assert ((gated == 0) <= (_run(disc_scene, pm_factor=2, pm_max_cost=0.9) == 0)).all()
    assert (gated[disc_scene[2]] == 0).mean() > 0.1  # still gates the disc where the plane was taken


def test_a_negative_max_cost_is_one_line():
    from pipelines.errors import GomvsError

    with pytest.raises(GomvsError, match="pm_max_cost must be at least 0"):
        ClassicConf(pm_max_cost=-0.1)
    with pytest.raises(GomvsError, match="pm_view_gap must be at least 0"):
        ClassicConf(pm_view_gap=float("nan"))


@pytest.mark.parametrize("name,value", [("pm_max_cost", float("nan")), ("var_floor_sigma", float("inf")),
                                        ("windows", [5, float("nan"), 5])])
def test_a_typed_nan_or_infinity_is_one_line(name, value):
    """`--option x=NaN` parses (JSON allows NaN and Infinity) but means nothing: refused in one line."""
    from pipelines.errors import GomvsError

    with pytest.raises(GomvsError, match="finite"):
        ClassicConf.checked({name: value})
