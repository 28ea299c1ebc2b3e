"""Pass 3 of the training-free method: confidence recounted against the neighbours' final depth maps.

Pass 2 (geometric.py) counts, for each reference pixel, the sources whose *pass-1* depth agrees with
the refined depth. Pass-1 maps are the photometric sweep's: where a neighbour's sweep failed (a dark
patch, motion blur) it cannot vote, although its pass-2 depth, after propagation and PatchMatch, may
now agree. ACMM's geometric pass recounts agreement on the final maps; pass 3 does that for the
confidence only (the depth is pass 2's, unchanged):

- the neighbours are the reference's ``recount_views`` best pair.txt views that have a final map
  (more than pass 2's sources: a surface some sources miss is often seen by a later neighbour);
- a neighbour votes with the forward-backward round trip of :func:`geometric.agreement`: within
  ``recount_px`` pixels and ``recount_rel`` of depth counts 1, within the pixels only counts
  ``recount_pixel_vote`` (a narrow video baseline: 1 % of depth is under a pixel of parallax);
- ``recount_need`` votes give full confidence (:func:`geometric.vote_confidence`), and the pixels
  without a signal of their own keep the same veto as in pass 2 (:func:`geometric.signal_gate`);
- ``recount="max"`` keeps the larger of pass 2's and the recounted confidence: the recount only adds
  pixels that more, or better, neighbours confirm. ``"replace"`` uses the recount alone.

The stage runs it after pass 2 of every view it needs (docs/depth_backends.md); it is a pure function
of the final depths and the cameras, deterministic, so its views can be spread over workers.
Shapes: S neighbours, h x w the reference's sample size.
"""

from __future__ import annotations

import torch

from . import cost as C
from . import geometric


def neighbours(pairs: list[int], view: int, have, n: int) -> list[int]:
    """The first ``n`` views of a view's pair.txt list (best first) that are in ``have``."""
    out = []
    for s in pairs:
        if s != view and s in have and s not in out:
            out.append(s)
        if len(out) == n:
            break
    return out


@torch.inference_mode()
def recount(imgs: torch.Tensor, K: torch.Tensor, E: torch.Tensor, depth: torch.Tensor, confidence: torch.Tensor,
            nb_depths: list[torch.Tensor | None], conf, valid_hw: tuple[int, int] | None = None) -> torch.Tensor:
    """The pass-3 confidence [h,w] in [0,1] of one reference view.

    imgs [V,3,h,w] or [1,3,h,w] in [0,1] (only the reference, index 0, is read: its signal gate); K [V,3,3],
    E [V,4,4] (reference first, then the neighbours); depth [h,w] the reference's final depth (0 =
    none); confidence [h,w] its pass-2 confidence; nb_depths per neighbour its final depth [h,w] at
    the reference's sample size (0 = none) or None; conf: ClassicConf (recount_* fields, windows,
    flat_votes); valid_hw (h, w) of the real pixels or None.
    """
    if conf.recount == "off" or not any(d is not None for d in nb_depths):
        return confidence
    depth = depth.float()
    strict, pixel = geometric.agreement(depth, K.float(), E.float(), [None if d is None else d.float() for d in nb_depths],
                                        conf.recount_px, conf.recount_rel)
    c = geometric.vote_confidence(strict, pixel, conf.recount_need, conf.recount_pixel_vote) * (depth > 0)
    gray = C.to_gray(imgs[:1].float())
    win = conf.windows[-1]
    c = geometric.signal_gate(c, strict, geometric.flat_windows(gray, win, valid_hw),
                              geometric.clipped_pixels(gray)[0, 0], conf.flat_votes)
    if valid_hw is not None:  # padding holds no real pixels
        mask = torch.zeros_like(c, dtype=torch.bool)
        mask[: valid_hw[0], : valid_hw[1]] = True
        c = c * mask
    if conf.recount == "replace":
        return c
    return torch.maximum(confidence.float(), c)


def recount_sample(sample: dict, depth: torch.Tensor, confidence: torch.Tensor, nb_depths: list, conf) -> dict:
    """The depth stage's pass 3 on one prepared sample whose sources are the neighbours
    (docs/depth_backends.md): depth, confidence [H,W] the view's pass-2 maps, nb_depths the
    neighbours' pass-2 depths [H,W] (0 = none) or None. Returns the stage's result dict."""
    c = recount(torch.as_tensor(sample["imgs"]), torch.as_tensor(sample["intrinsics"]),
                torch.as_tensor(sample["extrinsics"]), depth, confidence, nb_depths, conf, sample.get("valid_hw"))
    return {"depth": depth, "confidence": c, "confidence_stages": []}
