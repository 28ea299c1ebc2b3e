"""PatchMatch's view gap (ClassicConf.pm_view_gap): a source whose best candidate plane costs more than
the gap above the best source's gets no weight, so a pixel that one source sees whole is scored by
it alone. The rule on hand-made costs (its effect on grazing surfaces is measured in
benchmarks/bench_depth_errors.py's slant bins; an analytic plane at 70 degrees whose sources 2-4 see
a nearer plane over 60 % of their frame gave no difference: ACMH already drops sources that match
nothing)."""

from __future__ import annotations

import torch

from pipelines.depth.classic import patchmatch as PM


def test_sources_beyond_the_gap_lose_their_weight():
    # [C,S,N]: pixel 0, source 0 matches every candidate well, source 1 a little worse (within the
    # gap), source 2 matches something else still "well" (0.45-0.6: ACMH keeps it); pixel 1: no
    # source passes ACMH's counts (plain mean), source 1 is the best by far
    costs = torch.tensor([[[0.10, 1.0], [0.15, 0.3], [0.45, 1.1]],
                          [[0.12, 1.0], [0.18, 0.4], [0.50, 1.0]],
                          [[0.20, 1.1], [0.25, 0.9], [0.60, 1.0]]])
    acmh = PM.view_weights(costs, good=0.8, bad=1.2, beta=0.3)
    assert bool((acmh[:, 0] > 0).all()) and bool((acmh[:, 1] == 1).all())  # the behaviour the gap changes
    gap = PM.view_weights(costs, good=0.8, bad=1.2, beta=0.3, gap=0.1)
    assert torch.equal(gap[:2, 0], acmh[:2, 0]) and gap[2, 0] == 0
    assert gap[1, 1] == 1 and gap[0, 1] == 0 and gap[2, 1] == 0
    # a source no pixel may use never becomes the best one
    use = torch.tensor([[1.0, 1.0], [1.0, 0.0], [1.0, 1.0]])
    u = PM.view_weights(costs, good=0.8, bad=1.2, beta=0.3, use=use, gap=0.1)
    assert u[1, 1] == 0 and u.sum(0).min() > 0
