"""How a synthetic scene looks: albedo brightness and contrast, pattern, exposure between views, and
what a real camera and real materials add.

The default ``Look()`` renders exactly what the renderer always did (every knob neutral), so
scenes and tests made before keep their pixels. The other presets make the cases a depth method
finds hard and that the plain look under-represents (issue #12): dark and low-contrast albedo,
repetitive patterns, near-uniform walls, exposure and white-balance changes between views. The
"photo" presets add what the procedural renderer lacks and other renderers and real photos have
(a method scored well on this project's scenes and far worse on another renderer's): glossy
highlights that move with the view (no longer photo-consistent), lens blur, vignetting, sensor
noise that grows with the signal, and JPEG compression. A benchmark should score a method on
presets it was not tuned on.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from ..errors import GomvsError


@dataclass(frozen=True)
class Look:
    albedo_gain: float = 1.0
    """Multiplies every textured albedo (< 1: dark surfaces)."""
    contrast: float = 1.0
    """Texture amplitude about each material's mean colour (< 1: low contrast)."""
    pattern: str = "noise"
    """"noise" (the procedural texture) or "stripes" (periodic bands: repetitive, ambiguous along them)."""
    flat_walls: float = 0.0
    """Share of the flat parts (walls, ground, boxes) drawn near-uniform (texture amplitude 4 %)."""
    exposure_stops: float = 0.0
    """Per-view exposure drawn uniformly in +- this many stops."""
    white_balance: float = 0.0
    """Per-view, per-channel gain drawn uniformly in 1 +- this."""
    specular: float = 0.0
    """Blinn-Phong highlight strength (times the light's colour): view-dependent, so a highlight sits
    at a different surface point in each view."""
    shininess: float = 30.0
    """Blinn-Phong exponent of the highlight (larger: smaller, sharper highlights)."""
    blur: float = 0.0
    """Lens blur: Gaussian sigma in pixels, on linear light."""
    vignette: float = 0.0
    """Light lost at the image corners (cos^4-like fall-off scaled to this fraction)."""
    sensor_noise: float = 0.0
    """Noise std at full white, linear light; it scales with sqrt(signal) (shot noise) plus a quarter
    of it as read noise, so dark surfaces get the worst signal-to-noise, as on a real sensor."""
    jpeg: int = 0
    """JPEG quality each image goes through (0: none); the scene still stores PNG."""

    def __post_init__(self):
        if self.pattern not in ("noise", "stripes"):
            raise GomvsError(f"synth look: pattern '{self.pattern}' is not one of noise, stripes")
        if not (0 < self.albedo_gain <= 4 and 0 <= self.contrast <= 4 and 0 <= self.flat_walls <= 1
                and 0 <= self.exposure_stops <= 4 and 0 <= self.white_balance < 1
                and 0 <= self.specular <= 4 and 1 <= self.shininess <= 1000 and 0 <= self.blur <= 10
                and 0 <= self.vignette < 1 and 0 <= self.sensor_noise <= 1 and 0 <= self.jpeg <= 100):
            raise GomvsError("synth look: a value is out of range (gain (0,4], contrast [0,4], flat_walls [0,1], "
                             "exposure_stops [0,4], white_balance [0,1), specular [0,4], shininess [1,1000], "
                             "blur [0,10] px, vignette [0,1), sensor_noise [0,1], jpeg 0-100)")

    @property
    def plain(self) -> bool:
        return self == Look()

    def as_dict(self) -> dict:
        return asdict(self)

    def view_gain(self, seed: int, view: int) -> np.ndarray | None:
        """Linear RGB gain of one view [3] (exposure x white balance), None when neutral."""
        if self.exposure_stops == 0 and self.white_balance == 0:
            return None
        rng = np.random.default_rng([int(seed), 53, int(view)])  # own stream: the noise draws stay as before
        e = 2.0 ** rng.uniform(-self.exposure_stops, self.exposure_stops)
        return (e * (1 + rng.uniform(-self.white_balance, self.white_balance, 3))).astype(np.float32)


LOOKS: dict[str, Look] = {
    "plain": Look(),
    "dark": Look(albedo_gain=0.12, contrast=0.6),
    "lowcontrast": Look(contrast=0.2),
    "stripes": Look(pattern="stripes"),
    "walls": Look(flat_walls=0.7, contrast=0.5),
    "exposure": Look(exposure_stops=0.7, white_balance=0.15),
    # several at once, as a real capture has them
    "hard": Look(albedo_gain=0.35, contrast=0.4, flat_walls=0.4, exposure_stops=0.5, white_balance=0.1),
    # a camera and glossy materials on the plain look, then on the hard one
    "photo": Look(specular=0.35, shininess=25.0, blur=0.7, vignette=0.35, sensor_noise=0.02, jpeg=85),
    "hard-photo": Look(albedo_gain=0.35, contrast=0.4, flat_walls=0.4, exposure_stops=0.5, white_balance=0.1,
                       specular=0.35, shininess=25.0, blur=0.7, vignette=0.35, sensor_noise=0.02, jpeg=85),
}


def get_look(look: "Look | str | None") -> Look:
    if look is None:
        return Look()
    if isinstance(look, Look):
        return look
    if look not in LOOKS:
        raise GomvsError(f"synth look '{look}' is unknown; choose one of {', '.join(LOOKS)}")
    return LOOKS[look]


def restyle(look: Look, col: np.ndarray, pm: np.ndarray, mat, flat: bool, pid: int, s: int,
            detail: np.ndarray) -> np.ndarray:
    """Apply the look to one material's albedo ``col`` [N,3] at points ``pm`` [N,3] (float32).

    ``detail`` is the fine fbm of the plain texture (values ~[0,1]); stripes reuse it as a weak
    irregularity so the bands repeat without being exactly identical (like tiles or bricks).
    """
    if look.pattern == "stripes":
        axis = np.random.default_rng([s, 7]).normal(size=3).astype(np.float32)
        axis /= np.linalg.norm(axis)
        period = np.float32(mat.scale / 5.0)
        band = 0.5 + 0.5 * np.tanh(4.0 * np.sin(2 * np.pi * (pm @ axis) / period))
        lum = (0.35 + 0.75 * band + 0.25 * (detail - 0.5))[:, None]
        col = np.clip(0.5 * (mat.colors[0] + mat.colors[1]) * lum, 0, 1).astype(np.float32)
    amp = look.contrast
    if flat and look.flat_walls > 0 and np.random.default_rng([s, pid, 11]).uniform() < look.flat_walls:
        amp = min(amp, 0.04)
    if amp != 1.0:
        mean = col.mean(0, keepdims=True)
        col = mean + amp * (col - mean)
    return np.clip(col * look.albedo_gain, 0, 1).astype(np.float32)


def camera_linear(look: Look, img: np.ndarray, K: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The lens and the sensor on one view's linear image [H,W,3] float32 (before gamma): blur,
    vignetting, then signal-dependent noise (drawn from ``rng``, the view's own stream)."""
    import cv2

    h, w = img.shape[:2]
    if look.blur > 0:
        img = cv2.GaussianBlur(img, (0, 0), look.blur, borderType=cv2.BORDER_REFLECT)
    if look.vignette > 0:
        # cos^4 of the ray angle, rescaled so the farthest corner loses `vignette` of its light
        y, x = np.mgrid[0:h, 0:w].astype(np.float32)
        r2 = ((x - K[0, 2]) / K[0, 0]) ** 2 + ((y - K[1, 2]) / K[1, 1]) ** 2
        fall = 1.0 / (1.0 + r2) ** 2
        low = float(fall.min())
        img = img * (1.0 - look.vignette * (1.0 - fall) / max(1.0 - low, 1e-6))[..., None]
    if look.sensor_noise > 0:
        sigma = look.sensor_noise * (np.sqrt(np.clip(img, 0, None)) + 0.25)
        img = img + rng.standard_normal(img.shape, dtype=np.float32) * sigma
    return img.astype(np.float32)


def camera_encoded(look: Look, image: np.ndarray) -> np.ndarray:
    """A uint8 RGB image [H,W,3] through JPEG at the look's quality (unchanged at 0)."""
    if not look.jpeg:
        return image
    import cv2

    ok, buf = cv2.imencode(".jpg", image[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, int(look.jpeg)])
    return cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1].copy()
