"""The training-free method's C kernels (pipelines/depth/classic/*.c) against the torch paths they
replace: the same figures to float rounding, on inputs that exercise every border and layout case."""

from __future__ import annotations

import pytest
import torch

from pipelines.depth.classic import cost as C
from pipelines.depth.classic import native


@pytest.mark.parametrize("S,D,h,w,k", [(4, 5, 37, 53, 5), (3, 2, 20, 31, 9), (2, 3, 6, 7, 5), (1, 1, 4, 3, 3)])
def test_c_zncc_matches_the_torch_path(S, D, h, w, k):
    """zncc_kernels.c gives zncc_volume's ZNCC: windows larger than the image, borders, a
    non-contiguous warp slice (as warp_sources returns it), invalid pixels and flat patches."""
    if native.zncc_lib() is None:
        pytest.skip("no C compiler: only the torch path exists here")
    gen = torch.Generator().manual_seed(S * 1000 + h)
    full = torch.rand(S, 2, D, h, w, generator=gen)
    full[:, :, :, : h // 2, : w // 2] = 0.5  # a flat patch: variance floor only
    warped = full[:, :1]  # [S,1,D,h,w], planes contiguous, sources strided
    assert S == 1 or not warped.is_contiguous()
    valid = torch.rand(S, D, h, w, generator=gen) > 0.2
    ref = torch.rand(1, 1, h, w, generator=gen)
    a = C.zncc_volume(ref, warped, valid, k, 1e-4, use_native=False)
    b = C.zncc_volume(ref, warped, valid, k, 1e-4)
    assert b.shape == (S, D, h, w)
    assert torch.equal(b == -1, a == -1) and bool((~valid).any())
    # torch's vectorised sqrt is not correctly rounded (AVX512: 0.6 % of values 1 ulp off); the C
    # kernel's is, so the two differ by at most an ulp or two of the ZNCC
    assert float((a - b).abs().max()) < 1e-6
    assert float(b[valid].abs().max()) <= 1.0
