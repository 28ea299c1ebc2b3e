"""The GoMVS network as a depth-stage backend: ``make_backend(conf, device)(sample) -> dict``.

The sample / result contract is the depth stage's (pipelines/depth/stage.py, docs/depth_backends.md).
"""

from __future__ import annotations

import cv2
import numpy as np
import torch

from ... import log
from ...errors import GomvsError
from . import gcp
from .checkpoint import load_gomvs
from .cpu_features import cpu_bf16_native
from .model import stage_projections

DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16, "fp16": torch.float16}


def effective_precision(precision: str, device: torch.device) -> str:
    """The precision the network runs at: bf16 on a CPU without bf16 hardware runs float32.

    Why: there torch's bf16 GEMMs and oneDNN's bf16 convolutions fall back to scalar code. On an
    AVX2 CPU (AMD EPYC, 2 cores) single-thread bf16 torch.mm ran 1.4-2.7 GFLOP/s against 35-78 in
    float32, and a 640x512 bf16 forward took over 83 CPU s (killed at 4 min) where fp32 took 9.4 and
    the official formulation 70.8; float32 is the faster and the exact answer. ``GOMVS_CPU_BF16=1``
    keeps bf16 (the behaviour before)."""
    if precision == "bf16" and device.type == "cpu" and not cpu_bf16_native():
        return "fp32"
    return precision


def _normals_fn():
    """normals_from_depth of the normals package (gomvs.md section 2), or None when it is missing."""
    try:
        from ...normals.from_depth import normals_from_depth
    except ImportError:  # not built: GCP then stays fronto-parallel for every stage
        return None
    return lambda depth, K: normals_from_depth(depth.float(), K.float())


def _resize_linear(a: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """cv2 bilinear resize (the official test script's resize of stage confidences)."""
    if a.shape == hw:
        return a
    return cv2.resize(a, (hw[1], hw[0]), interpolation=cv2.INTER_LINEAR)


class GomvsBackend:
    """Holds the loaded network; call with one sample, or ``predict_batch`` with several."""

    def __init__(self, conf, device: torch.device):
        if not conf.weights:
            raise GomvsError("the gomvs method needs a checkpoint: give --weights CKPT (or use --method classic)")
        self.device = device
        self.precision = effective_precision(conf.precision, device)
        if self.precision != conf.precision:
            log.logger.info("gomvs: this CPU has no bf16 instructions (AVX512-BF16 / AMX), so --precision %s "
                            "runs float32, which is faster here (GOMVS_CPU_BF16=1 keeps bf16)", conf.precision)
        dtype = DTYPES[self.precision]
        self.model = load_gomvs(conf.weights, ndepths=conf.ndepths, depth_interval_ratios=conf.interval_ratios,
                                inverse_depth=conf.inverse_depth)
        # channels_last_3d is what makes oneDNN's bf16 (AMX) 3-D convs fast; on CUDA cuDNN prefers it too
        # for half types. fp32 on CPU keeps the plain layout (identical depth to the official order).
        channels_last = dtype != torch.float32
        max_elems = conf.max_elems if conf.max_elems and conf.max_elems > 0 else None
        self.model.configure(impl="banded", max_elems=max_elems, channels_last=channels_last, dtype=dtype)
        self.model.to(device)
        self.normal_fn = _normals_fn()
        self.warned = False

    def __call__(self, sample: dict) -> dict:
        return self.predict_batch([sample])[0]

    def predict_batch(self, samples: list[dict]) -> list[dict]:
        shapes = {tuple(s["imgs"].shape) for s in samples}
        # The release's loader resizes the normal map from its own resolution straight to each stage.
        normals = [s.get("normal_native") if s.get("normal_native") is not None else s["normal"] for s in samples]
        with_normal = {None if n is None else tuple(n.shape) for n in normals}
        if len(shapes) > 1 or len(with_normal) > 1:  # stackable groups only
            return [r for s in samples for r in self.predict_batch([s])]
        imgs = torch.stack([s["imgs"] for s in samples]).to(self.device)
        ext = torch.stack([s["extrinsics"] for s in samples]).to(self.device)
        intr = torch.stack([s["intrinsics"] for s in samples]).to(self.device)
        dv = torch.stack([torch.as_tensor(s["depth_values"], dtype=torch.float32) for s in samples]).to(self.device)
        normal = None
        if normals[0] is not None:
            normal = torch.stack(normals).to(self.device)
        with torch.inference_mode():
            out = self.model(imgs, stage_projections(ext, intr), dv, normal, normal_fn=self.normal_fn)
        results = []
        H, W = imgs.shape[-2:]
        for b in range(len(samples)):
            confs = [_resize_linear(out[f"stage{s}"]["photometric_confidence"][b].float().cpu().numpy(), (H, W))
                     for s in (1, 2, 3)]
            # Official test.py: conf_final = conf3 * resize(conf1) * resize(conf2).
            final = confs[2] * confs[0] * confs[1]
            results.append({"depth": out["depth"][b].float().cpu(), "confidence": torch.from_numpy(final),
                            "confidence_stages": [torch.from_numpy(c) for c in confs]})
        return results


def make_backend(conf, device: torch.device) -> GomvsBackend:
    """Build the GoMVS backend for the depth stage (loads and checks the checkpoint once)."""
    if conf.precision == "fp16" and device.type == "cpu":
        raise GomvsError("--precision fp16 needs CUDA; on CPU use bf16 (fast on AMX/AVX512-BF16 CPUs) or fp32")
    if conf.precision == "bf16" and device.type == "cuda" and not torch.cuda.is_bf16_supported():
        raise GomvsError("this GPU has no bf16 support; use --precision fp16 or fp32")
    log.logger.debug("gomvs backend: %s, %s, band budget %s elements", device, conf.precision,
                     conf.max_elems or gcp.DEFAULT_MAX_ELEMS)
    return GomvsBackend(conf, device)
