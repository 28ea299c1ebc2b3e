"""High-resolution normals from a square-input model: overlapping tiles, rotation-aligned and blended.

This is a generalisation of MonoSDF's ``generate_high_res_map.py`` (reference/gomvs.md, section 2),
which is hard-coded for 1080x1920 images. Here any image size works, and it is model-independent:
the model is a *predictor*, a callable ``tiles [N,3,S,S] in [0,1] -> normals [N,3,S,S]`` (any
length; zero vectors = no prediction).

Why the rotations: a monocular model predicts each tile as if it were a whole photo, so every tile
comes back in a slightly different frame. Each tile is therefore rotated onto the part of the mosaic
it overlaps (orthogonal Procrustes without reflection), blended in with feathered weights, and the
finished mosaic is rotated once more onto a prediction of the whole image, which fixes the frame
that the chain of tiles drifted to.

Order of work (it streams: only one batch of tiles is held at a time):
1. The whole image, resized to fit the tile (aspect kept, replicate-padded), is predicted first in
   its own predictor call.
2. The tiles, in raster order, are predicted in batches of ``batch_size``; each tile is aligned to
   the mosaic so far (its left and upper neighbours) and accumulated.
3. The mosaic is renormalised and rotated onto the whole-image prediction.

Small images: an image whose shorter side is below the tile size is upscaled (bilinear) so that
its shorter side equals the tile size, and the result is resized back, so the output always has
the input's size. An image equal to the tile size is a single tile.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Iterator

import torch
import torch.nn.functional as F
from torch import Tensor

Predictor = Callable[[Tensor], Tensor]

__all__ = ["TilingConf", "predict_tiled", "tile_boxes", "procrustes_rotation", "feather_weights",
           "TileMosaic", "Predictor"]


@dataclass(frozen=True)
class TilingConf:
    tile_size: int = 384
    """Square model input S, in pixels of the working image (Omnidata: 384)."""
    overlap: int = 192
    """Minimum overlap of neighbouring tiles in pixels (MonoSDF used 240 of 360); the grid is spread
    evenly, so the real overlap is at least this."""
    batch_size: int = 4
    """Tiles per predictor call."""
    scale: float = 1.0
    """Working resolution = image size x scale (MonoSDF: 384/360). The output is at image size."""
    align_global: bool = True
    """Rotate the mosaic onto a whole-image prediction at the end."""


def tile_starts(length: int, tile: int, overlap: int) -> list[int]:
    """Start offsets of tiles covering [0, length) with at least ``overlap`` shared pixels."""
    if length <= tile:
        return [0]
    stride = max(tile - overlap, 1)
    n = math.ceil((length - tile) / stride) + 1
    return [round(i * (length - tile) / (n - 1)) for i in range(n)]


def tile_boxes(h: int, w: int, tile: int, overlap: int) -> list[tuple[int, int]]:
    """Top-left corners (y, x) of the tiles over an h x w image, in raster order."""
    return [(y, x) for y in tile_starts(h, tile, overlap) for x in tile_starts(w, tile, overlap)]


def feather_weights(tile: int, ramp: int, device=None) -> Tensor:
    """[S,S] blending weights: linear ramp over ``ramp`` pixels at each edge, 1 inside.

    Floored at a small positive value so that a pixel covered by one tile still keeps it.
    """
    i = torch.arange(tile, dtype=torch.float32, device=device)
    edge = torch.minimum(i + 1, tile - i) / max(ramp, 1)
    r = edge.clamp(1e-3, 1.0)
    return r[:, None] * r[None, :]


def procrustes_rotation(src: Tensor, dst: Tensor, weight: Tensor | None = None) -> Tensor:
    """Rotation R [3,3] minimising sum w |R src_i - dst_i|^2 (no reflection); src, dst [3,M].

    Rotation only, no centroid subtraction: normals are directions, not points.
    """
    w = torch.ones(src.shape[1], dtype=src.dtype, device=src.device) if weight is None else weight
    Hm = (src * w) @ dst.T  # [3,3] = sum w src dst^T
    U, _, Vh = torch.linalg.svd(Hm.double())
    V = Vh.T
    d = torch.sign(torch.linalg.det(V @ U.T))
    d = torch.where(d == 0, torch.ones_like(d), d)
    D = torch.diag(torch.stack([torch.ones_like(d), torch.ones_like(d), d]))
    return (V @ D @ U.T).to(src.dtype)


def _unit(n: Tensor, dim: int = 0) -> Tensor:
    """L2-normalise along ``dim``; (near) zero vectors stay zero (= invalid)."""
    norm = n.norm(dim=dim, keepdim=True)
    return torch.where(norm > 1e-6, n / norm.clamp(min=1e-12), torch.zeros_like(n))


class TileMosaic:
    """Accumulates rotation-aligned, feathered tiles into an [3,H,W] normal map."""

    def __init__(self, h: int, w: int, tile: int, ramp: int, device=None, min_overlap: int = 64):
        self.acc = torch.zeros(3, h, w, device=device)
        self.wsum = torch.zeros(h, w, device=device)
        self.tile = tile
        self.weight = feather_weights(tile, ramp, device)
        self.min_overlap = min_overlap  # fewer shared valid pixels -> no alignment (first tile, gaps)

    def add(self, normals: Tensor, y: int, x: int) -> Tensor:
        """Align tile normals [3,S,S] to the mosaic over their overlap, then blend them in.

        Returns the rotation that was applied (identity when there was no usable overlap).
        """
        s = self.tile
        n = _unit(normals.float())
        valid = n.abs().sum(0) > 0
        acc = self.acc[:, y:y + s, x:x + s]
        ws = self.wsum[y:y + s, x:x + s]
        overlap = valid & (ws > 0)
        R = torch.eye(3, device=n.device)
        if int(overlap.sum()) >= self.min_overlap:
            dst = _unit(acc)[:, overlap]
            # Weight by both sides' confidence in the blend, so the thin feathered rim counts less.
            wgt = (self.weight[overlap] * ws[overlap]).clamp(min=1e-6)
            R = procrustes_rotation(n[:, overlap], dst, wgt)
            n = (R @ n.reshape(3, -1)).reshape(3, s, s)
        wt = self.weight * valid
        acc += n * wt
        ws += wt
        return R

    def result(self) -> Tensor:
        """[3,H,W] unit normals; zero where no tile gave a prediction."""
        return _unit(self.acc)


def _fit_whole(image: Tensor, s: int) -> tuple[Tensor, tuple[int, int]]:
    """Resize [3,H,W] to fit an s x s square (aspect kept), replicate-pad; returns the valid (h, w)."""
    _, h, w = image.shape
    f = s / max(h, w)
    hh, ww = max(1, round(h * f)), max(1, round(w * f))
    small = F.interpolate(image[None], (hh, ww), mode="bilinear", align_corners=False, antialias=True)
    padded = F.pad(small, (0, s - ww, 0, s - hh), mode="replicate")
    return padded[0], (hh, ww)


def _batches(items: list, size: int) -> Iterator[list]:
    for i in range(0, len(items), max(size, 1)):
        yield items[i:i + size]


def _resize_normals(n: Tensor, h: int, w: int) -> Tensor:
    """Bilinear resize of a [3,h0,w0] normal map, renormalised; a zero (invalid) pixel's
    neighbours still interpolate, which is fine for blurry-edged model outputs."""
    if n.shape[1:] == (h, w):
        return n
    return _unit(F.interpolate(n[None], (h, w), mode="bilinear", align_corners=False)[0])


@torch.no_grad()
def predict_tiled(image: Tensor, predictor: Predictor, conf: TilingConf = TilingConf(),
                  progress: Callable[[Iterator], Iterator] | None = None) -> Tensor:
    """Normals for an image of any size with a square-input predictor.

    Args:
        image: [3,H,W] float RGB in [0,1] (any H, W >= 1).
        predictor: ``[N,3,S,S] -> [N,3,S,S]`` normals in the tile's camera frame (need not be unit).
        conf: tile size S, overlap, batch size, working scale, global alignment.
        progress: optional wrapper for the batch iterator (e.g. a progress bar).

    Returns:
        [3,H,W] float32 unit normals (zero where nothing was predicted), in the frame of the
        whole-image prediction when ``conf.align_global`` (else of the first tile).
    """
    if image.ndim != 3 or image.shape[0] != 3:
        raise ValueError(f"image must be [3,H,W], got {tuple(image.shape)}")
    s = conf.tile_size
    if conf.overlap >= s:
        raise ValueError(f"overlap ({conf.overlap}) must be smaller than the tile size ({s})")
    _, h0, w0 = image.shape
    image = image.float()
    # Working resolution; a short side below one tile is upscaled to exactly one tile.
    f = max(conf.scale, s / min(h0, w0))
    hw, ww = max(s, round(h0 * f)), max(s, round(w0 * f))
    work = image if (hw, ww) == (h0, w0) else F.interpolate(
        image[None], (hw, ww), mode="bilinear", align_corners=False, antialias=(f < 1))[0]

    whole = None
    if conf.align_global:
        sq, (vh, vw) = _fit_whole(image, s)
        whole = _unit(predictor(sq[None])[0].float())[:, :vh, :vw]

    boxes = tile_boxes(hw, ww, s, conf.overlap)
    mosaic = TileMosaic(hw, ww, s, ramp=conf.overlap, device=image.device)
    batches = list(_batches(boxes, conf.batch_size))
    for batch in (progress(batches) if progress else batches):
        tiles = torch.stack([work[:, y:y + s, x:x + s] for y, x in batch])
        pred = predictor(tiles)
        if pred.shape != tiles.shape:
            raise ValueError(f"predictor returned {tuple(pred.shape)} for tiles {tuple(tiles.shape)}")
        for (y, x), n in zip(batch, pred):
            mosaic.add(n, y, x)
    out = mosaic.result()

    if whole is not None:
        ref = _resize_normals(whole, hw, ww)
        both = (out.abs().sum(0) > 0) & (ref.abs().sum(0) > 0)
        if int(both.sum()) >= 3:
            R = procrustes_rotation(out[:, both], ref[:, both])
            out = (R @ out.reshape(3, -1)).reshape(3, hw, ww)
    return _resize_normals(out, h0, w0)
