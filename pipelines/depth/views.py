"""The depth stage's view plans and samples: which sources each reference view gets, checked up
front, and the backend's input tensors for one view (the resize/pad rules of the release's test loader).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .. import log
from ..errors import GomvsError
from ..io import Camera, find_normal_file, read_image, read_normal
from ..lazy import lazy_import
from ..workspace import Workspace

if TYPE_CHECKING:
    from .options import DepthConf

cv2 = lazy_import("cv2")
torch = lazy_import("torch")

BASE = 32  # the network's size multiple (three stride-2 levels below the 1/4 stage)
LIST_LEN = 192  # the official initial hypothesis list length


def image_size(path: Path) -> tuple[int, int]:
    """(W, H) from a PNG/JPEG header without decoding; other formats are decoded."""
    with open(path, "rb") as f:
        head = f.read(26)
        if head[:8] == b"\x89PNG\r\n\x1a\n" and len(head) >= 24:
            w, h = struct.unpack(">II", head[16:24])
            return int(w), int(h)
        if head[:2] == b"\xff\xd8":
            f.seek(2)
            while True:
                marker = f.read(2)
                if len(marker) < 2 or marker[0] != 0xFF:
                    break
                if marker[1] in (0xD8, 0x01) or 0xD0 <= marker[1] <= 0xD7:
                    continue
                (length,) = struct.unpack(">H", f.read(2))
                if 0xC0 <= marker[1] <= 0xCF and marker[1] not in (0xC4, 0xC8, 0xCC):
                    h, w = struct.unpack(">HH", f.read(5)[1:5])
                    return int(w), int(h)
                f.seek(length - 2, 1)
    img = read_image(path)
    return img.shape[1], img.shape[0]


def check_camera_fits(cam: Camera, size: tuple[int, int], cam_path: Path, img_path: Path) -> None:
    """An image whose size differs from its K shows as a principal point far outside the image."""
    w, h = size
    cx, cy = cam.K[0, 2], cam.K[1, 2]
    if not (-0.1 * w <= cx <= 1.1 * w and -0.1 * h <= cy <= 1.1 * h):
        raise GomvsError(f"{cam_path}: principal point ({cx:.1f}, {cy:.1f}) lies far outside the {w}x{h} image "
                         f"{img_path.name}; K must be at the image's resolution (rescale K or the image)")


def depth_values(cam: Camera, interval_scale: float) -> np.ndarray:
    """The official 192-value initial list, as the release's test loader (general_eval) builds it.

    From line 11's own numbers: with a depth_num (3rd field) the interval becomes num * interval / 192
    (a 4th field, depth_max, is ignored there, as the release ignores it, unless it disagrees with
    min + num * interval: then it is the span, as the BlendedMVS loader reads it); times
    interval_scale; then ``np.arange(min, interval * 191.5 + min, interval, dtype=float32)``. The
    float32 arange matters: numpy fills it in float32 from its first step, which is not the float64
    list rounded (the last value, which sets the range, can differ by an ulp and flip a WTA tie).
    """
    dmin, dint = float(cam.depth_min), float(cam.depth_interval)
    if cam.depth_num is not None:
        dmax = dmin + int(cam.depth_num) * dint
        if cam.depth_max is not None and abs(float(cam.depth_max) - dmax) > 1e-4 * abs(dmax - dmin):
            dmax = float(cam.depth_max)
        dint = (dmax - dmin) / LIST_LEN
    elif cam.depth_max is not None:
        dint = (float(cam.depth_max) - dmin) / LIST_LEN
    dint *= interval_scale
    return np.arange(dmin, dint * (LIST_LEN - 0.5) + dmin, dint, dtype=np.float32)


def network_size(w: int, h: int, max_size: tuple[int, int]) -> tuple[int, int]:
    """Resized (w, h) keeping the aspect so that w <= max W and h <= max H (never upscaled)."""
    s = min(1.0, max_size[0] / w, max_size[1] / h)
    return (w, h) if s >= 1.0 else (max(1, int(round(w * s))), max(1, int(round(h * s))))


def _pad_to(a: np.ndarray, ph: int, pw: int) -> np.ndarray:
    """Replicate-pad an [H,W,(C)] array at the bottom/right to (ph, pw)."""
    h, w = a.shape[:2]
    if (h, w) == (ph, pw):
        return a
    return cv2.copyMakeBorder(a, 0, ph - h, 0, pw - w, cv2.BORDER_REPLICATE)


# ------------------------------------------------------------------------------------ samples
@dataclass
class ViewPlan:
    """One reference view, checked before any work: its sources, cameras and depth list."""

    view: int
    sources: list[int]
    cams: dict[int, Camera]
    sizes: dict[int, tuple[int, int]]
    dvals: np.ndarray


def plan_views(ws: Workspace, conf: DepthConf) -> tuple[list[ViewPlan], list[int]]:
    """Check every selected view and its sources up front; returns (plans, views without sources)."""
    ids = ws.view_ids()
    views = conf.views if conf.views is not None else ids
    unknown = [v for v in views if v not in ids]
    if unknown:
        raise GomvsError(f"{ws.cams_dir}: no cam file for view(s) {unknown[:5]}; check --views")
    pairs = ws.pairs()
    cams: dict[int, Camera] = {}
    sizes: dict[int, tuple[int, int]] = {}

    def load(v: int) -> None:
        if v not in cams:
            cam = ws.camera(v)  # NaN / malformed cams raise one line naming the file
            img = ws.image_path(v)
            sizes[v] = image_size(img)
            check_camera_fits(cam, sizes[v], ws.cam_path(v), img)
            cams[v] = cam

    plans, lonely, dropped = [], [], set()
    for v in views:
        load(v)
        srcs = []
        for s, _ in pairs.get(v, []):
            if s == v or s in srcs:
                continue
            if s not in ids:
                dropped.add(s)
                continue
            srcs.append(s)
            if len(srcs) == conf.num_views - 1:
                break
        if not srcs:
            lonely.append(v)
            continue
        for s in srcs:
            load(s)
        cam = cams[v]
        if not (cam.depth_min > 0 and cam.depth_interval > 0):
            raise GomvsError(f"{ws.cam_path(v)}: no usable depth range on line 11 (depth_min {cam.depth_min}, "
                             f"interval {cam.depth_interval}); rerun `gomvs sfm` or fix the cam file")
        # Official loader: fewer sources than asked -> pad with the first source.
        srcs = srcs + [srcs[0]] * (conf.num_views - 1 - len(srcs))
        plans.append(ViewPlan(v, srcs, {u: cams[u] for u in [v, *srcs]}, {u: sizes[u] for u in [v, *srcs]},
                              depth_values(cam, conf.interval_scale)))
    if dropped:
        log.warn(f"pair.txt lists source views with no cam file ({sorted(dropped)[:5]}); they are left out")
    if lonely:
        log.warn(f"{len(lonely)} view(s) have no source views in pair.txt and are skipped: {lonely[:8]}")
    return plans, lonely


def prepare_sample(ws: Workspace, plan: ViewPlan, conf: DepthConf, device: torch.device,
                   source_images: bool = True) -> dict:
    """The backend's input for one reference view (``source_images=False``: ``imgs`` holds the
    reference only, [1,3,H,W], the sources' cameras still scaled from their recorded sizes; pass 3).

    Keys: ``imgs`` [V,3,H,W] float32 RGB/255 (reference first, padded to a multiple of 32);
    ``extrinsics`` [V,4,4]; ``intrinsics`` [V,3,3] at (H, W); ``depth_values`` [192] (official list);
    ``depth_range`` (dmin, dmax); ``depth_interval`` (dmax - dmin) / 192; ``normal`` [3,H,W] unit
    camera-frame normals or None; ``normal_native`` the same map at its file's resolution [3,Hn,Wn]
    when that differs and no padding is needed (else None); ``view_id``; ``valid_hw`` (h, w) of the real pixels (top-left).
    """
    ref_w, ref_h = plan.sizes[plan.view]
    w, h = network_size(ref_w, ref_h, conf.max_size)
    ph, pw = -(-h // BASE) * BASE, -(-w // BASE) * BASE
    imgs, exts, Ks = [], [], []
    for u in [plan.view, *plan.sources]:
        if u != plan.view and not source_images:
            iw, ih = plan.sizes[u]  # image_size() of the same file when the plan was made
        else:
            img = read_image(ws.image_path(u))
            iw, ih = img.shape[1], img.shape[0]
            if (iw, ih) != (w, h):
                img = cv2.resize(img, (w, h), interpolation=cv2.INTER_LINEAR)
            imgs.append(_pad_to(img, ph, pw))
        cam = plan.cams[u].scaled(w / iw, h / ih)
        exts.append(cam.extrinsic)
        Ks.append(cam.K)
    normal = native = None
    npath = find_normal_file(ws.path("normals"), plan.view)
    if npath is not None:
        n = read_normal(npath, unit=False)  # [3,Hn,Wn] as the release's loader decodes it: not renormalised
        if (ph, pw) == (h, w) and n.shape[1:] != (h, w):
            # The map at its own resolution too: the network then resizes it to each stage in one
            # bilinear step, as the release's test loader does (resizing twice rounds differently).
            native = torch.from_numpy(n)
        if n.shape[1:] != (h, w):
            n = torch.nn.functional.interpolate(torch.from_numpy(n)[None], size=(h, w), mode="bilinear",
                                                align_corners=False)[0].numpy()
        normal = torch.from_numpy(np.ascontiguousarray(_pad_to(n.transpose(1, 2, 0), ph, pw).transpose(2, 0, 1)))
    arr = np.stack(imgs).astype(np.float32) / 255.0
    dv = plan.dvals
    return {
        "imgs": torch.from_numpy(arr).permute(0, 3, 1, 2).contiguous().to(device),
        "extrinsics": torch.from_numpy(np.stack(exts)).float().to(device),
        "intrinsics": torch.from_numpy(np.stack(Ks)).float().to(device),
        "depth_values": torch.from_numpy(dv).to(device),
        "depth_range": (float(dv[0]), float(dv[-1])),
        "depth_interval": float(dv[-1] - dv[0]) / LIST_LEN,
        "normal": None if normal is None else normal.float().to(device),
        "normal_native": None if native is None else native.float().to(device),
        "view_id": plan.view,
        "valid_hw": (h, w),
    }
