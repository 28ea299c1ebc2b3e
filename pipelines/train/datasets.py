"""Training datasets: DTU (MVSNet-preprocessed training layout), BlendedMVS, and synthetic scenes.

Every dataset returns a *raw* sample at its native resolution; :func:`pipelines.train.augment.prepare`
turns it into network input (crop/scale to the training size, colour jitter, per-stage pyramids).

Raw sample (numpy):
| key | shape | meaning |
|---|---|---|
| `images` | [V,H,W,3] uint8 | reference first, then sources |
| `K` | [V,3,3] float64 | intrinsics at H,W |
| `E` | [V,4,4] float64 | world->camera |
| `depth` | [H,W] float32 | reference GT z-depth, 0 = none |
| `mask` | [H,W] bool | where the GT is trusted |
| `normal` | [3,H,W] float32 | reference normals, camera frame (zero = unknown) |
| `depth_values` | [192] float32 | the loader's initial hypothesis list (gomvs.md 3.2) |
| `id` | str | names the sample in messages (NaN loss) |

Every dataset checks at construction that all files it will read exist, and raises a one-line
GomvsError naming the first missing one, so a long run never dies hours in on a missing file.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import cv2
import numpy as np
from torch.utils.data import Dataset

from pipelines.errors import GomvsError
from pipelines.io import read_cam, read_image, read_normal, read_pair, read_pfm

# MVSNet's DTU validation scans (the training list is every other non-evaluation scan). [recalled]
DTU_VAL_SCANS = (3, 5, 17, 21, 28, 35, 37, 38, 40, 43, 56, 59, 66, 67, 82, 86, 106, 117)
DTU_EVAL_SCANS = (1, 4, 9, 10, 11, 12, 13, 15, 23, 24, 29, 32, 33, 34, 48, 49, 62, 75, 77, 110, 114, 118)


def hypothesis_list(depth_min: float, interval: float, n: int = 192) -> np.ndarray:
    """The loaders' initial list: ``arange(min, min + n*interval, interval)``, exactly n values."""
    return (depth_min + interval * np.arange(n, dtype=np.float64)).astype(np.float32)


def _pick_views(srcs: list[int], n_src: int, mode: str) -> list[int]:
    """Source views: 'first' = the first n of pair.txt (DTU); 'ends' = first and last halves (BlendedMVS:
    src[:4] + src[-4:] for 9 views). Short lists are padded with the first source (official test loader)."""
    if not srcs:
        return []
    if mode == "ends" and len(srcs) > n_src:
        half = n_src // 2
        picked = srcs[:n_src - half] + (srcs[-half:] if half else [])
    else:
        picked = srcs[:n_src]
    return picked + [srcs[0]] * (n_src - len(picked))


class _FileCheck:
    """Collects required paths in read order; raises on the first that is absent."""

    def __init__(self, dataset: str, root: Path) -> None:
        self.dataset, self.root, self.seen = dataset, root, set()

    def need(self, path: Path) -> None:
        if path in self.seen:
            return
        self.seen.add(path)
        if not os.path.isfile(path):
            raise GomvsError(f"{self.dataset} dataset at {self.root}: missing file {path}; "
                             "complete the download or point --root at the right folder")


def split_scans(found: list[str], val_wanted: list[str], val: list[str] | None) -> tuple[list[str], list[str]]:
    """(train, val) scans. Explicit ``val`` wins; else the dataset's usual validation scans that are
    present; else the last scan is held out (when there are at least two)."""
    if val is None:
        val = [s for s in found if s in set(val_wanted)]
        if not val and len(found) > 1:
            val = found[-1:]
    train = [s for s in found if s not in set(val)]
    return train, val


def _scan_key(name: str):
    m = re.search(r"(\d+)", name)
    return (int(m.group(1)) if m else 1 << 30, name)


# ----------------------------------------------------------------------------------------- DTU
def dtu_scans(root: Path) -> list[str]:
    rect = Path(root) / "Rectified"
    if not rect.is_dir():
        raise GomvsError(f"DTU dataset at {root}: missing folder {rect}; expected the MVSNet training layout "
                         "(Rectified/, Cameras/, Depths_raw/)")
    scans = sorted((p.name[:-len("_train")] for p in rect.iterdir() if p.is_dir() and p.name.endswith("_train")),
                   key=_scan_key)
    if not scans:
        raise GomvsError(f"DTU dataset at {root}: no scan folders Rectified/scanN_train/")
    return scans


class DTUTrain(Dataset):
    """DTU as MVSNet preprocessed it (``dtu_yao``, gomvs.md 3.2): 640x512 images, cams with K at
    160x128 (stage 1), 1600x1200 GT depth resized to 800x600 and centre-cropped to 640x512.
    All 7 lights are separate samples. Normals: ``normal_root/{scan}_train/{vid:06d}_normal.npy``,
    or ``normal_root=None`` to derive them from the GT depth (the authors' "GT normal" ablation)."""

    def __init__(self, root: Path, scans: list[str], views: int = 5, lights=range(7), interval_scale: float = 1.06,
                 normal_root: Path | None = None) -> None:
        self.root, self.views, self.interval_scale = Path(root), views, interval_scale
        self.normal_root = None if normal_root is None else Path(normal_root)
        check = _FileCheck("DTU", self.root)
        pair_path = self.root / "Cameras" / "pair.txt"
        check.need(pair_path)
        pairs = read_pair(pair_path)
        self.metas = []
        for scan in scans:
            for light in lights:
                for ref, srcs in pairs.items():
                    src = _pick_views([s for s, _ in srcs], views - 1, "first")
                    self.metas.append((scan, light, ref, src))
        for scan, light, ref, src in self.metas:
            for v in [ref] + src:
                check.need(self._img(scan, v, light))
                check.need(self._cam(v))
            check.need(self._depth(scan, ref))
            check.need(self._mask(scan, ref))
            if self.normal_root is not None:
                check.need(self._normal(scan, ref))
        if not self.metas:
            raise GomvsError(f"DTU dataset at {self.root}: no samples (no scans or an empty pair.txt)")

    def _img(self, scan, v, light):
        return self.root / "Rectified" / f"{scan}_train" / f"rect_{v + 1:03d}_{light}_r5000.png"

    def _cam(self, v):
        return self.root / "Cameras" / "train" / f"{v:08d}_cam.txt"

    def _depth(self, scan, v):
        return self.root / "Depths_raw" / scan / f"depth_map_{v:04d}.pfm"

    def _mask(self, scan, v):
        return self.root / "Depths_raw" / scan / f"depth_visual_{v:04d}.png"

    def _normal(self, scan, v):
        return self.normal_root / f"{scan}_train" / f"{v:06d}_normal.npy"

    def __len__(self) -> int:
        return len(self.metas)

    @staticmethod
    def _crop_hr(arr: np.ndarray) -> np.ndarray:
        """1600x1200 -> nearest 800x600 -> centre crop 640x512 (official ``prepare_img``)."""
        arr = cv2.resize(arr, (800, 600), interpolation=cv2.INTER_NEAREST)
        return arr[44:44 + 512, 80:80 + 640]

    def __getitem__(self, i: int) -> dict:
        scan, light, ref, src = self.metas[i]
        images, Ks, Es = [], [], []
        for v in [ref] + src:
            images.append(read_image(self._img(scan, v, light)))
            cam = read_cam(self._cam(v))
            K = cam.K.copy()
            K[:2] *= 4.0  # the file's K is at 160x128 (stage 1); the images are 640x512
            Ks.append(K)
            Es.append(cam.extrinsic)
            if v == ref:
                dvals = hypothesis_list(cam.depth_min, cam.depth_interval * self.interval_scale)
        depth = self._crop_hr(read_pfm(self._depth(scan, ref)))
        vis = cv2.imread(str(self._mask(scan, ref)), cv2.IMREAD_GRAYSCALE)
        if vis is None:
            raise GomvsError(f"{self._mask(scan, ref)}: unreadable mask image")
        mask = self._crop_hr(vis) > 10
        h, w = images[0].shape[:2]
        if depth.shape != (h, w):
            raise GomvsError(f"{self._depth(scan, ref)}: GT depth must be 1600x1200 (Depths_raw), got "
                             f"{depth.shape[1]}x{depth.shape[0]} after the official resize")
        if self.normal_root is not None:
            normal = _resize_normal(read_normal(self._normal(scan, ref)), w, h)
        else:
            normal = normals_from_depth(depth, Ks[0])
        return {"images": np.stack(images), "K": np.stack(Ks), "E": np.stack(Es), "depth": depth.astype(np.float32),
                "mask": mask & (depth > 0), "normal": normal, "depth_values": dvals,
                "id": f"{scan}/light{light}/view{ref}"}


# ----------------------------------------------------------------------------------------- BlendedMVS
def blendedmvs_scans(root: Path) -> tuple[list[str], list[str]]:
    """(all scans, the release's validation scans if its list file is present)."""
    root = Path(root)
    if not root.is_dir():
        raise GomvsError(f"BlendedMVS dataset: {root} is not a folder")
    found = sorted(p.name for p in root.iterdir() if (p / "blended_images").is_dir())
    if not found:
        raise GomvsError(f"BlendedMVS dataset at {root}: no scene folders with blended_images/ inside")
    val: list[str] = []
    for name in ("validation_list.txt", "BlendedMVS_validation.txt"):
        if (root / name).is_file():
            val = (root / name).read_text().split()
            break
    return found, val


class BlendedMVSTrain(Dataset):
    """BlendedMVS low-res (``bld_train``): 768x576 images, cams with full-resolution K, rendered GT depth;
    views = reference + first and last sources (9 views: src[:4] + src[-4:]). Mask = GT inside the
    192-hypothesis range. Normals: ``normal_root/{scan}/{vid:06d}_normal.npy`` or derived from GT depth."""

    def __init__(self, root: Path, scans: list[str], views: int = 9, normal_root: Path | None = None) -> None:
        self.root, self.views = Path(root), views
        self.normal_root = None if normal_root is None else Path(normal_root)
        check = _FileCheck("BlendedMVS", self.root)
        self.metas = []
        for scan in scans:
            pair_path = self.root / scan / "cams" / "pair.txt"
            check.need(pair_path)
            for ref, srcs in read_pair(pair_path).items():
                if not srcs:
                    continue
                self.metas.append((scan, ref, _pick_views([s for s, _ in srcs], views - 1, "ends")))
        for scan, ref, src in self.metas:
            for v in [ref] + src:
                check.need(self._img(scan, v))
                check.need(self._cam(scan, v))
            check.need(self._depth(scan, ref))
            if self.normal_root is not None:
                check.need(self._normal(scan, ref))
        if not self.metas:
            raise GomvsError(f"BlendedMVS dataset at {self.root}: no samples")

    def _img(self, scan, v):
        return self.root / scan / "blended_images" / f"{v:08d}.jpg"

    def _cam(self, scan, v):
        return self.root / scan / "cams" / f"{v:08d}_cam.txt"

    def _depth(self, scan, v):
        return self.root / scan / "rendered_depth_maps" / f"{v:08d}.pfm"

    def _normal(self, scan, v):
        return self.normal_root / scan / f"{v:06d}_normal.npy"

    def __len__(self) -> int:
        return len(self.metas)

    def __getitem__(self, i: int) -> dict:
        scan, ref, src = self.metas[i]
        images, Ks, Es = [], [], []
        for v in [ref] + src:
            images.append(read_image(self._img(scan, v)))
            cam = read_cam(self._cam(scan, v))
            Ks.append(cam.K.copy())
            Es.append(cam.extrinsic)
            if v == ref:
                dmin, dmax = cam.depth_range()
                interval = (dmax - dmin) / 192.0
                dvals = hypothesis_list(dmin, interval)
        depth = read_pfm(self._depth(scan, ref))
        h, w = images[0].shape[:2]
        if depth.shape != (h, w):
            depth = cv2.resize(depth, (w, h), interpolation=cv2.INTER_NEAREST)
        mask = (depth >= dvals[0]) & (depth <= dvals[-1])
        if self.normal_root is not None:
            normal = _resize_normal(read_normal(self._normal(scan, ref)), w, h)
        else:
            normal = normals_from_depth(depth, Ks[0])
        return {"images": np.stack(images), "K": np.stack(Ks), "E": np.stack(Es), "depth": depth.astype(np.float32),
                "mask": mask & (depth > 0), "normal": normal, "depth_values": dvals, "id": f"{scan}/view{ref}"}


# ----------------------------------------------------------------------------------------- synthetic
class SyntheticScenes(Dataset):
    """Random scenes rendered on the fly (``pipelines.synth``): sample i is scene i of its split, so a
    run of N samples sees N different scenes, and the validation split uses a disjoint seed range
    (held-out scenes). ``num_scenes`` > 0 cycles through that many scenes instead (for overfitting
    tests and cheap CPU runs); rendered scenes are then cached in memory (per loader worker).

    GT normals are exact; ``normal_noise`` (radians, std) adds a smooth perturbation so the network does
    not learn to trust normals more than a monocular model or depth-derived normals deserve."""

    shuffle = False  # sample i is already a random scene; a permutation of 10**9 indices would be waste

    def __init__(self, views: int = 3, size: tuple[int, int] = (320, 256), seed: int = 0, split: str = "train",
                 kind: str = "mix", num_scenes: int = 0, length: int = 10 ** 9, normal_noise: float = 0.05,
                 image_noise: float = 1.0) -> None:
        try:
            from pipelines import synth
        except ImportError as e:
            raise GomvsError(f"synthetic training data needs pipelines.synth ({e})") from None
        self.views, self.size, self.seed, self.split, self.kind = views, tuple(size), seed, split, kind
        self.num_scenes, self.normal_noise, self.image_noise = num_scenes, normal_noise, image_noise
        self.length = length
        self._cache: dict[int, dict] = {}
        kinds = list(synth.KINDS)
        if kind != "mix" and kind not in kinds:
            raise GomvsError(f"unknown synthetic scene kind '{kind}'; choose one of mix, {', '.join(kinds)}")
        self.kinds = kinds if kind == "mix" else [kind]
        if views < 2:
            raise GomvsError(f"synthetic training needs at least 2 views, got {views}")

    def __len__(self) -> int:
        return self.length

    def scene_seed(self, i: int) -> int:
        # Disjoint seed ranges per split: validation scenes are never training scenes.
        base = 7_000_000 if self.split == "val" else 0
        j = i % self.num_scenes if self.num_scenes else i
        return int((self.seed * 1_000_003 + base + j) % (2 ** 31 - 1))

    def __getitem__(self, i: int) -> dict:
        s = self.scene_seed(i)
        if s in self._cache:
            return self._cache[s]
        from pipelines import synth

        kind = self.kinds[s % len(self.kinds)]
        rng = np.random.default_rng([s, 11])
        for attempt in range(8):  # a random camera can miss the scene; draw again (deterministically)
            scene = synth.make_scene(kind, s + attempt * 104_729)
            cams = synth.sample_cameras(scene, self.views, self.size, s + attempt * 104_729)
            out = synth.render_views(scene, cams, self.size, noise_sigma=self.image_noise, seed=s)
            # The reference is the middle camera of the arc; sources by closeness along it.
            ref = self.views // 2
            order = sorted(range(self.views), key=lambda v: (abs(v - ref), v))
            depth = out["depth"][ref].astype(np.float32)
            if (depth > 0).mean() > 0.2:
                break
        else:
            raise GomvsError(f"synthetic scene {kind} seed {s}: no camera set sees enough surface")
        normal = out["normals"][ref].astype(np.float32)
        if self.normal_noise > 0:
            normal = perturb_normals(normal, self.normal_noise, rng)
        # Depth range as SfM would give it: the seen range widened by a random margin (the network
        # must not rely on the GT filling the range exactly).
        d = depth[depth > 0]
        lo = float(d.min()) * (1 - rng.uniform(0.02, 0.15))
        hi = float(d.max()) * (1 + rng.uniform(0.02, 0.15))
        dvals = hypothesis_list(lo, (hi - lo) / 192.0)
        sample = {"images": out["images"][order],
                  "K": np.stack([cams[v].K for v in order]).astype(np.float64),
                  "E": np.stack([cams[v].extrinsic for v in order]).astype(np.float64), "depth": depth,
                  "mask": depth > 0, "normal": normal, "depth_values": dvals,
                  "id": f"synthetic/{self.split}/{kind}/seed{s}"}
        if self.num_scenes:
            self._cache[s] = sample
        return sample


# ----------------------------------------------------------------------------------------- helpers
def _resize_normal(n: np.ndarray, w: int, h: int) -> np.ndarray:
    """Released normal maps may have another resolution; stretch bilinearly as the official loader does."""
    if n.shape[1:] == (h, w):
        return n
    return np.stack([cv2.resize(c, (w, h), interpolation=cv2.INTER_LINEAR) for c in n]).astype(np.float32)


def normals_from_depth(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Camera-frame unit normals [3,H,W] from GT z-depth [H,W], facing the camera, zero = unknown.

    Uses the normals package's closed form (the same normals `gomvs depth` falls back to, with
    discontinuity rejection); central differences when that package is absent."""
    try:
        import torch

        from pipelines.normals.from_depth import normals_from_depth as closed_form
    except ImportError:
        return _normals_central(depth, K)
    n = closed_form(torch.from_numpy(depth.astype(np.float32))[None], torch.from_numpy(K.astype(np.float32)),
                    max_depth_jump=0.05)
    return n[0].numpy().astype(np.float32)


def _normals_central(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Central differences of back-projected points; zero where a neighbour has no depth."""
    h, w = depth.shape
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    Kinv = np.linalg.inv(K)
    rays = np.stack([xs, ys, np.ones_like(xs)], -1) @ Kinv.T
    P = rays * depth[..., None]
    dx = np.zeros_like(P)
    dy = np.zeros_like(P)
    dx[:, 1:-1] = P[:, 2:] - P[:, :-2]
    dy[1:-1] = P[2:] - P[:-2]
    n = np.cross(dx, dy)
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    v = np.pad(depth > 0, 1)  # a normal needs all four neighbours on the surface
    ok = (norm[..., 0] > 0) & v[1:-1, 1:-1] & v[1:-1, 2:] & v[1:-1, :-2] & v[2:, 1:-1] & v[:-2, 1:-1]
    n = np.where(ok[..., None], n / np.maximum(norm, 1e-12), 0.0)
    flip = np.einsum("hwc,hwc->hw", n, rays) > 0
    n[flip] *= -1
    return np.ascontiguousarray(n.transpose(2, 0, 1)).astype(np.float32)


def perturb_normals(normal: np.ndarray, sigma: float, rng: np.random.Generator) -> np.ndarray:
    """Add a smooth random field (std ``sigma`` per component, ~1/8-image correlation length) and
    renormalise; unknown (zero) normals stay zero."""
    _, h, w = normal.shape
    gh, gw = max(2, h // 16), max(2, w // 16)
    field = np.stack([cv2.resize(rng.normal(0, sigma, (gh, gw)).astype(np.float32), (w, h),
                                 interpolation=cv2.INTER_CUBIC) for _ in range(3)])
    valid = np.abs(normal).sum(0) > 0
    n = normal + field
    n /= np.maximum(np.linalg.norm(n, axis=0, keepdims=True), 1e-8)
    return np.where(valid[None], n, 0.0).astype(np.float32)
