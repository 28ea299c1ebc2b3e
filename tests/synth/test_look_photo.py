"""The "photo" looks: a camera and glossy materials on top of the procedural renderer. The GT must stay
the exact surface's, and each effect must be there, measured on the images (tiny sizes, fast)."""

from __future__ import annotations

import numpy as np
import pytest

from pipelines.errors import GomvsError
from pipelines.geometry import backproject, project
from pipelines.synth import make_scene, sample_cameras
from pipelines.synth.look import LOOKS, Look
from pipelines.synth.render import render_view

SIZE = (160, 120)


def _views(look: Look, seed: int = 10800, n: int = 2):
    scene = make_scene("object", seed=seed)
    scene.look = look
    cams = sample_cameras(scene, n, SIZE, seed=seed)
    return cams, [render_view(scene, c, SIZE, gain=look.view_gain(seed, i),
                              camera_rng=np.random.default_rng([seed, 59, i])) for i, c in enumerate(cams)]


@pytest.fixture(scope="module")
def plain_and_photo():
    return _views(Look()), _views(LOOKS["photo"])


def test_gt_is_the_same_surface_whatever_the_look(plain_and_photo):
    (_, plain), (_, photo) = plain_and_photo
    for a, b in zip(plain, photo):
        assert np.array_equal(a["depth"], b["depth"]) and np.array_equal(a["normal"], b["normal"])
        assert np.abs(a["image"].astype(int) - b["image"]).mean() > 2  # ... but the pictures differ


def _view_change(cams, out):
    """Median colour difference of the same surface points seen in views 0 and 1 [grey levels]."""
    d0, d1 = out[0]["depth"], out[1]["depth"]
    h, w = d0.shape
    ys, xs = np.nonzero(d0 > 0)
    uv, z = project(backproject(d0, cams[0].K, cams[0].extrinsic)[ys, xs], cams[1].K, cams[1].extrinsic)
    u, v = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
    ok = (u >= 0) & (u < w) & (v >= 0) & (v < h) & (z > 0)
    ok[ok] &= np.abs(d1[v[ok], u[ok]] - z[ok]) < 0.01 * z[ok]
    c0 = out[0]["image"][ys[ok], xs[ok]].astype(float)
    c1 = out[1]["image"][v[ok], u[ok]].astype(float)
    return np.abs(c0 - c1).mean(1)


def test_photo_views_disagree_more_on_the_same_surface(plain_and_photo):
    """Highlights, noise and vignetting break the plain look's photo-consistency, but the images still
    match far better than chance (a method can work on them)."""
    (cams, plain), (_, photo) = plain_and_photo
    dp, dq = _view_change(cams, plain), _view_change(cams, photo)
    assert np.median(dq) > 1.5 * np.median(dp)  # measured 12.3 against 4.7 grey levels
    _, glossy = _views(Look(specular=1.0, shininess=10.0))
    assert np.median(_view_change(cams, glossy)) > 2 * np.median(dp)  # highlights alone: 18.3
    shuffled = np.abs(photo[0]["image"].reshape(-1, 3)[:2000].astype(float)
                      - np.random.default_rng(1).permutation(photo[1]["image"].reshape(-1, 3))[:2000]).mean(1)
    assert np.median(dq) < 0.5 * np.median(shuffled)


def test_each_camera_effect_is_measurable():
    base = _views(Look(), n=1)[1][0]["image"].astype(float)
    corner = lambda im: im[:12, :12].mean() / im[54:66, 74:86].mean()  # noqa: E731
    vig = _views(Look(vignette=0.5), n=1)[1][0]["image"].astype(float)
    assert corner(vig) < 0.92 * corner(base)  # corners darker, relative to the centre
    blur = _views(Look(blur=1.5), n=1)[1][0]["image"].astype(float)
    grad = lambda im: np.abs(np.diff(im, axis=1)).mean()  # noqa: E731
    assert grad(blur) < 0.75 * grad(base)
    noisy = _views(Look(sensor_noise=0.05), n=1)[1][0]["image"].astype(float)
    assert 1.0 < np.abs(noisy - base).mean() < 12.0
    spec = _views(Look(specular=1.0, shininess=10.0), n=1)[1][0]["image"].astype(float)
    assert (spec >= base - 1).all() and (spec - base).max() > 40  # highlights only add light


def test_out_of_range_look_is_one_error():
    with pytest.raises(GomvsError, match="out of range"):
        Look(jpeg=101)
    with pytest.raises(GomvsError, match="out of range"):
        Look(vignette=1.0)
