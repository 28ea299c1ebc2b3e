"""Raw sample -> network input: scale/crop to the training size, colour jitter, per-stage pyramids.

Output (torch, float32; the DataLoader adds the batch dimension B):
| key | shape | meaning |
|---|---|---|
| `imgs` | [V,3,H,W] | RGB / 255 (no mean/std normalisation, as the release) |
| `proj` | {stage1,2,3: [V,2,4,4]} | [0] = world->camera, [1][:3,:3] = K at the stage's resolution (H/4, H/2, H) |
| `depth_values` | [192] | the loader's initial hypothesis list |
| `normal` | [3,H,W] | reference normals |
| `depth`, `mask` | {stageS: [h_s,w_s]} | GT depth and validity, nearest-downsampled (pixel i of stage s = pixel i*2^(3-s)) |
| `id` | str | sample name |

Geometry follows DESIGN.md: resizing by (sx, sy) scales K's rows (integer-pixel convention), cropping
shifts the principal point. Normals are directions in the camera frame, so neither changes them.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch

STAGE_SCALES = {"stage1": 4, "stage2": 2, "stage3": 1}


@dataclass
class Augment:
    """Training-time augmentation (off = the release, which uses none).

    scale: (lo, hi) random zoom factor relative to the smallest scale that covers the crop; 1,1 = none.
    jitter: strength of per-view colour jitter (brightness/contrast/saturation/gamma); 0 = none.
      Per-view jitter mimics exposure and white-balance differences between photos.
    noise: std of additive pixel noise in 8-bit units; 0 = none.
    """

    scale: tuple[float, float] = (1.0, 1.0)
    jitter: float = 0.0
    noise: float = 0.0

    @property
    def active(self) -> bool:
        return self.scale != (1.0, 1.0) or self.jitter > 0 or self.noise > 0


def _resize_crop(raw: dict, size: tuple[int, int], aug: Augment | None, rng: np.random.Generator) -> dict:
    """Resize so the image covers ``size`` (times a random zoom), then crop (random when augmenting,
    centred otherwise). Returns a raw-format dict at exactly ``size``."""
    W, H = size
    imgs = raw["images"]
    h, w = imgs.shape[1:3]
    base = max(W / w, H / h)
    zoom = rng.uniform(*aug.scale) if aug is not None and aug.scale != (1.0, 1.0) else 1.0
    s = base * max(zoom, 1.0)
    K = raw["K"].copy()
    depth, mask, normal = raw["depth"], raw["mask"], raw["normal"]
    if abs(s - 1.0) > 1e-9:
        nw, nh = max(W, int(round(w * s))), max(H, int(round(h * s)))
        sx, sy = nw / w, nh / h
        interp = cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR
        imgs = np.stack([cv2.resize(im, (nw, nh), interpolation=interp) for im in imgs])
        # GT and normals: nearest, so no depth is invented across occlusion edges.
        depth = cv2.resize(depth, (nw, nh), interpolation=cv2.INTER_NEAREST)
        mask = cv2.resize(mask.astype(np.uint8), (nw, nh), interpolation=cv2.INTER_NEAREST) > 0
        normal = np.stack([cv2.resize(c, (nw, nh), interpolation=cv2.INTER_NEAREST) for c in normal])
        K[:, 0, :] *= sx
        K[:, 1, :] *= sy
        h, w = nh, nw
    if (h, w) != (H, W):
        random_crop = aug is not None and aug.active
        y0 = int(rng.integers(0, h - H + 1)) if random_crop else (h - H) // 2
        x0 = int(rng.integers(0, w - W + 1)) if random_crop else (w - W) // 2
        imgs = imgs[:, y0:y0 + H, x0:x0 + W]
        depth, mask = depth[y0:y0 + H, x0:x0 + W], mask[y0:y0 + H, x0:x0 + W]
        normal = normal[:, y0:y0 + H, x0:x0 + W]
        K[:, 0, 2] -= x0
        K[:, 1, 2] -= y0
    return dict(raw, images=np.ascontiguousarray(imgs), K=K, depth=np.ascontiguousarray(depth),
                mask=np.ascontiguousarray(mask), normal=np.ascontiguousarray(normal))


def colour_jitter(imgs: np.ndarray, aug: Augment, rng: np.random.Generator) -> np.ndarray:
    """[V,H,W,3] uint8 -> float32 [V,H,W,3] in [0,1]; a shared component plus a smaller per-view one."""
    x = imgs.astype(np.float32) / 255.0
    if aug.jitter > 0:
        j = aug.jitter
        shared = rng.uniform(-j, j, 4)
        out = []
        for im in x:
            b, c, s, g = shared + rng.uniform(-j / 3, j / 3, 4)
            mean = im.mean()
            im = (im - mean) * (1 + c) + mean  # contrast
            im = im * (1 + b)  # brightness
            grey = im.mean(-1, keepdims=True)
            im = grey + (im - grey) * (1 + s)  # saturation
            im = np.clip(im, 0, 1) ** np.exp(g)  # gamma
            out.append(im)
        x = np.stack(out)
    if aug.noise > 0:
        x = x + rng.normal(0, aug.noise / 255.0, x.shape).astype(np.float32)
    return np.clip(x, 0, 1).astype(np.float32)


def prepare(raw: dict, size: tuple[int, int], aug: Augment | None = None,
            rng: np.random.Generator | None = None) -> dict:
    """Raw dataset sample -> the network's training input (table above). ``size`` = (W, H), multiples of 32."""
    rng = rng if rng is not None else np.random.default_rng(0)
    W, H = size
    if W % 32 or H % 32:
        raise ValueError(f"training size {W}x{H} must be a multiple of 32")
    raw = _resize_crop(raw, size, aug, rng)
    if aug is not None:
        imgs = colour_jitter(raw["images"], aug, rng)
    else:
        imgs = raw["images"].astype(np.float32) / 255.0
    V = imgs.shape[0]
    proj, depth, mask = {}, {}, {}
    for stage, f in STAGE_SCALES.items():
        P = np.zeros((V, 2, 4, 4), np.float32)
        P[:, 0] = raw["E"]
        K = raw["K"].copy()
        K[:, :2] /= f
        P[:, 1, :3, :3] = K
        P[:, 1, 3, 3] = 1.0
        proj[stage] = torch.from_numpy(P)
        depth[stage] = torch.from_numpy(np.ascontiguousarray(raw["depth"][::f, ::f]).astype(np.float32))
        mask[stage] = torch.from_numpy(np.ascontiguousarray(raw["mask"][::f, ::f]).astype(np.float32))
    return {
        "imgs": torch.from_numpy(np.ascontiguousarray(imgs.transpose(0, 3, 1, 2))),
        "proj": proj,
        "depth_values": torch.from_numpy(np.asarray(raw["depth_values"], np.float32)),
        "normal": torch.from_numpy(np.ascontiguousarray(raw["normal"], dtype=np.float32)),
        "depth": depth,
        "mask": mask,
        "id": raw["id"],
    }


class TrainingSamples(torch.utils.data.Dataset):
    """Wraps a raw dataset for training. Index = *global sample counter* g (not a dataset index): g maps
    to a dataset item through a per-epoch permutation seeded by (seed, epoch), and the augmentation RNG
    is seeded by (seed, g). So any run, interrupted or not, sees exactly the same samples at the same
    step, which is what makes resumed training reproduce an uninterrupted one."""

    def __init__(self, base, size, aug: Augment | None, seed: int, shuffle: bool = True) -> None:
        self.base, self.size, self.aug, self.seed, self.shuffle = base, tuple(size), aug, seed, shuffle
        self._perm_epoch, self._perm = -1, None

    def __len__(self) -> int:
        return len(self.base)

    def item_index(self, g: int) -> int:
        n = len(self.base)
        if not self.shuffle:
            return g % n
        epoch = g // n
        if epoch != self._perm_epoch:
            self._perm = np.random.default_rng([self.seed, epoch]).permutation(n)
            self._perm_epoch = epoch
        return int(self._perm[g % n])

    def __getitem__(self, g: int) -> dict:
        raw = self.base[self.item_index(g)]
        return prepare(raw, self.size, self.aug, np.random.default_rng([self.seed, 1, g]))
