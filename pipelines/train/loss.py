"""The release's loss (``trans_mvsnet_loss``, gomvs.md 1.8) and the depth metrics logged with it.

Per stage s, with ``p`` the probability volume [B,D,h,w] over per-pixel hypotheses ``hyp`` [B,D,h,w]:
    gt_idx = argmin_k |hyp_k - gt|
    CE_s   = mean_b [ sum_pix mask * -log(p[gt_idx] + 1e-6) / (sum mask + 1e-6) ]
    total  = sum_s w_s * 2 * CE_s          (w = 1,1,1 in the release's scripts)
The release has no out-of-range masking: a GT outside a stage's hypothesis range is snapped to the
boundary hypothesis, which teaches the network to push mass to the edge of a wrong range.
``mask_out_of_range=True`` instead drops those pixels (GT further than half a step outside the range).
"""

from __future__ import annotations

import torch

STAGES = ("stage1", "stage2", "stage3")


def stage_ce(prob: torch.Tensor, hyp: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor,
             mask_out_of_range: bool = False) -> torch.Tensor:
    """prob, hyp [B,D,h,w]; gt, mask [B,h,w] -> scalar CE (float32, whatever the input dtype)."""
    prob, hyp, gt = prob.float(), hyp.float(), gt.float()
    valid = mask > 0.5
    if mask_out_of_range:
        step = (hyp[:, 1] - hyp[:, 0]).abs()
        lo = torch.minimum(hyp[:, 0], hyp[:, -1]) - 0.5 * step
        hi = torch.maximum(hyp[:, 0], hyp[:, -1]) + 0.5 * step
        valid = valid & (gt >= lo) & (gt <= hi)
    idx = (hyp - gt.unsqueeze(1)).abs().argmin(dim=1, keepdim=True)  # [B,1,h,w]
    p_gt = torch.gather(prob, 1, idx).squeeze(1)
    nll = -torch.log(p_gt + 1e-6)
    validf = valid.float()
    per_b = (nll * validf).sum(dim=(1, 2)) / (validf.sum(dim=(1, 2)) + 1e-6)
    return per_b.mean()


def gomvs_loss(outputs: dict, depth_gt: dict, mask: dict, weights=(1.0, 1.0, 1.0),
               mask_out_of_range: bool = False) -> tuple[torch.Tensor, dict]:
    """outputs[stageS] with prob_volume, depth_values [B,D,h,w]; depth_gt/mask[stageS] [B,h,w].
    Returns (total, {stageS: CE_s detached})."""
    total = 0.0
    parts = {}
    for w, stage in zip(weights, STAGES):
        out = outputs[stage]
        ce = stage_ce(out["prob_volume"], out["depth_values"], depth_gt[stage], mask[stage], mask_out_of_range)
        total = total + w * 2.0 * ce
        parts[stage] = ce.detach()
    return total, parts


@torch.no_grad()
def depth_metrics(depth: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor) -> dict:
    """Final-stage depth [B,h,w] vs GT: mean abs error (scene units), median relative error and the
    fraction within 1 % of the GT depth, over valid pixels of the whole batch."""
    valid = (mask > 0.5) & (gt > 0)
    if not valid.any():
        return {"abs": float("nan"), "rel_median": float("nan"), "within_1pct": float("nan")}
    d, g = depth.float()[valid], gt.float()[valid]
    err = (d - g).abs()
    rel = err / g
    return {"abs": err.mean().item(), "rel_median": rel.median().item(), "within_1pct": (rel < 0.01).float().mean().item()}
