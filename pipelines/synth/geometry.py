"""Procedural scenes for synthetic ground truth: meshes, materials, lights, and camera samplers.

World frame: z up, scene units (an object scene is ~7 units across, a facade storey ~3 units).
A scene is ONE triangle mesh (the exact ground truth) whose triangles are grouped into parts;
each part has a material (colour palette + texture scale, or a flat colour when textureless).
Every random choice comes from ``numpy.random.default_rng(seed)``, so a seed fixes the scene and a
new seed gives new geometry, textures, lighting and cameras.
"""

from __future__ import annotations

import colorsys
from dataclasses import dataclass, field

import numpy as np

from ..errors import GomvsError

KINDS = ("object", "street", "room")
UP = np.array([0.0, 0.0, 1.0])


@dataclass
class Material:
    colors: np.ndarray  # [3, 3] linear RGB palette: two region colours and a blotch colour
    scale: float  # size of the largest colour regions, scene units
    seed: int
    textureless: bool = False


@dataclass
class Part:
    name: str
    material: Material
    flat: bool  # made only of flat faces (boxes, quads): its interior pixels are "planar"


@dataclass
class Scene:
    """A procedural scene. ``vertices`` [N,3] float64, ``triangles`` [M,3] int64 (one exact GT mesh);
    per triangle: ``tri_part`` [M] part index, ``tri_normals`` [M,3] unit face normals (outward),
    ``tri_plane`` [M] plane id (-1 on curved parts). ``hint`` carries what the camera sampler needs."""

    kind: str
    seed: int
    vertices: np.ndarray
    triangles: np.ndarray
    tri_part: np.ndarray
    parts: list[Part]
    light_dir: np.ndarray  # unit, towards the light
    light_color: np.ndarray
    ambient: float
    sky: np.ndarray  # [2, 3] horizon-below and zenith colours
    textureless: bool
    hint: dict
    up: np.ndarray = field(default_factory=lambda: UP.copy())
    tri_normals: np.ndarray = field(init=False)
    tri_plane: np.ndarray = field(init=False)
    _rc: object = field(default=None, init=False, repr=False)

    def __post_init__(self) -> None:
        v = self.vertices[self.triangles]
        n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
        self.tri_area = 0.5 * np.linalg.norm(n, axis=1)
        self.tri_normals = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
        # plane id: (part, normal, offset) of flat parts; triangles of one face share it
        flat = self.planar_parts()[self.tri_part]
        off = np.einsum("ij,ij->i", self.tri_normals, v[:, 0])
        key = np.concatenate([self.tri_part[:, None], np.round(self.tri_normals * 1e4),
                              np.round(off * 1e4)[:, None]], 1)
        _, ids = np.unique(key, axis=0, return_inverse=True)
        self.tri_plane = np.where(flat, ids.reshape(-1), -1).astype(np.int32)

    # -- derived
    @property
    def bbox(self) -> np.ndarray:
        return np.stack([self.vertices.min(0), self.vertices.max(0)])

    @property
    def extent(self) -> float:
        b = self.bbox
        return float(np.linalg.norm(b[1] - b[0]))

    def planar_parts(self) -> np.ndarray:
        return np.array([p.flat for p in self.parts], bool)

    def textureless_parts(self) -> np.ndarray:
        return np.array([p.material.textureless for p in self.parts], bool)

    def raycaster(self):
        """Open3D RaycastingScene of the GT mesh, built on first use (not picklable: dropped on pickle)."""
        if self._rc is None:
            import open3d as o3d

            rc = o3d.t.geometry.RaycastingScene()
            rc.add_triangles(o3d.core.Tensor(self.vertices.astype(np.float32)),
                             o3d.core.Tensor(self.triangles.astype(np.uint32)))
            self._rc = rc
        return self._rc

    def texture(self, points: np.ndarray, parts: np.ndarray | None = None) -> np.ndarray:
        """The scene's texture function: linear-RGB albedo [N,3] at world points [N,3] on the
        surface (``parts`` [N] part ids; looked up from the closest triangle when omitted)."""
        from .render import albedo

        points = np.asarray(points, np.float64)
        if parts is None:
            import open3d as o3d

            closest = self.raycaster().compute_closest_points(o3d.core.Tensor(points.astype(np.float32)))
            parts = self.tri_part[closest["primitive_ids"].numpy().astype(np.int64)]
        return albedo(self, points, np.asarray(parts))

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_rc"] = None
        return state


# ----------------------------------------------------------------------------------------- primitives
def _o3d_arrays(mesh) -> tuple[np.ndarray, np.ndarray]:
    return np.asarray(mesh.vertices, np.float64).copy(), np.asarray(mesh.triangles, np.int64).copy()


def _rot_z(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def box(size, center, yaw: float = 0.0):
    import open3d as o3d

    v, f = _o3d_arrays(o3d.geometry.TriangleMesh.create_box(*size))
    v = (v - np.asarray(size) / 2) @ _rot_z(yaw).T + np.asarray(center)
    return v, f


def sphere(radius, center):
    import open3d as o3d

    v, f = _o3d_arrays(o3d.geometry.TriangleMesh.create_sphere(radius, resolution=40))
    return v + np.asarray(center), f


def cylinder(radius, height, center):
    import open3d as o3d

    v, f = _o3d_arrays(o3d.geometry.TriangleMesh.create_cylinder(radius, height, resolution=40, split=1))
    return v + np.asarray(center), f


def cone(radius, height, base_center):
    import open3d as o3d

    v, f = _o3d_arrays(o3d.geometry.TriangleMesh.create_cone(radius, height, resolution=40, split=1))
    return v + np.asarray(base_center), f


def torus(radius, tube, center):
    import open3d as o3d

    v, f = _o3d_arrays(o3d.geometry.TriangleMesh.create_torus(radius, tube, radial_resolution=40,
                                                              tubular_resolution=20))
    return v + np.asarray(center), f


def quad(origin, ex, ey):
    """Rectangle origin + [0,1] ex + [0,1] ey; its normal is ex x ey."""
    o, ex, ey = (np.asarray(a, np.float64) for a in (origin, ex, ey))
    v = np.stack([o, o + ex, o + ex + ey, o + ey])
    return v, np.array([[0, 1, 2], [0, 2, 3]])


# ----------------------------------------------------------------------------------------- builder
class _Builder:
    def __init__(self, rng: np.random.Generator):
        self.rng = rng
        self.verts: list[np.ndarray] = []
        self.tris: list[np.ndarray] = []
        self.tri_part: list[np.ndarray] = []
        self.parts: list[Part] = []
        self.n = 0

    def material(self, scale: float, hue=None, sat=(0.15, 0.75), val=(0.35, 0.95),
                 textureless=False) -> Material:
        rng = self.rng
        h0 = rng.uniform(0, 1) if hue is None else hue
        cols = []
        for k in range(3):  # related hues for the two region colours, a contrasting blotch colour
            h = (h0 + (rng.uniform(-0.12, 0.12) if k < 2 else rng.uniform(0.3, 0.7))) % 1.0
            cols.append(colorsys.hsv_to_rgb(h, rng.uniform(*sat), rng.uniform(*val)))
        cols = np.array(cols, np.float32) ** 2.2  # palette picked in sRGB, stored linear
        return Material(cols, scale, int(rng.integers(0, 2**31 - 1)), textureless)

    def add(self, name: str, material: Material, *meshes, flat: bool) -> int:
        pid = len(self.parts)
        self.parts.append(Part(name, material, flat))
        for v, f in meshes:
            self.verts.append(v)
            self.tris.append(f + self.n)
            self.tri_part.append(np.full(len(f), pid, np.int32))
            self.n += len(v)
        return pid

    def scene(self, kind: str, seed: int, textureless: bool, hint: dict) -> Scene:
        rng = self.rng
        az, el = rng.uniform(0, 2 * np.pi), np.radians(rng.uniform(30, 70))
        light = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        tint = np.array(colorsys.hsv_to_rgb(rng.uniform(0.05, 0.6), rng.uniform(0.0, 0.15), 1.0))
        sky_top = np.array(colorsys.hsv_to_rgb(rng.uniform(0.5, 0.65), rng.uniform(0.2, 0.6),
                                               rng.uniform(0.6, 0.9)))
        sky = np.stack([sky_top * 0.6 + 0.3, sky_top]) ** 2.2
        return Scene(kind, seed, np.concatenate(self.verts), np.concatenate(self.tris),
                     np.concatenate(self.tri_part), self.parts, light, tint * rng.uniform(1.0, 1.25),
                     float(rng.uniform(0.2, 0.4)), sky, textureless, hint)


def _object(rng, textureless: bool) -> Scene:
    b = _Builder(rng)
    hx, hy = rng.uniform(2.8, 3.5), rng.uniform(2.4, 3.5)  # table ~6-7 units across
    # textureless: the table goes flat-coloured, the largest and flattest surface of this kind
    b.add("table", b.material(rng.uniform(1.0, 2.0), textureless=textureless),
          box((2 * hx, 2 * hy, 0.3), (0, 0, -0.15)), flat=True)
    placed: list[tuple[float, float, float]] = []
    objects = []
    for _ in range(int(rng.integers(2, 6))):
        kind = rng.choice(["box", "box", "sphere", "cylinder", "torus", "cone"])
        for _try in range(30):
            if kind == "box":
                sx, sy, sz = rng.uniform(0.8, 2.0), rng.uniform(0.8, 2.0), rng.uniform(0.6, 2.4)
                r, h = np.hypot(sx, sy) / 2, sz
            elif kind == "sphere":
                r = rng.uniform(0.5, 1.1)
                h = 2 * r
            elif kind == "cylinder":
                r, h = rng.uniform(0.4, 0.9), rng.uniform(0.8, 2.6)
            elif kind == "torus":
                R, tube = rng.uniform(0.6, 1.0), rng.uniform(0.2, 0.35)
                r, h = R + tube, 2 * tube
            else:
                r, h = rng.uniform(0.5, 1.0), rng.uniform(1.0, 2.2)
            x, y = rng.uniform(-hx + r, hx - r), rng.uniform(-hy + r, hy - r)
            if all(np.hypot(x - px, y - py) > r + pr + 0.15 for px, py, pr in placed):
                break
        else:
            continue
        placed.append((x, y, r))
        if kind == "box":
            mesh = box((sx, sy, sz), (x, y, sz / 2), rng.uniform(0, np.pi))
        elif kind == "sphere":
            mesh = sphere(r, (x, y, r))
        elif kind == "cylinder":
            mesh = cylinder(r, h, (x, y, h / 2))
        elif kind == "torus":
            mesh = torus(R, tube, (x, y, tube))
        else:
            mesh = cone(r, h, (x, y, 0.0))
        objects.append((kind, mesh, r * r * h))
    for i, (kind, mesh, _) in enumerate(objects):
        mat = b.material(rng.uniform(0.5, 1.2), val=(0.5, 0.9))
        b.add(f"{kind}{i}", mat, mesh, flat=(kind == "box"))
    top = max(max(m[1][0][:, 2].max() for m in objects), 1.0)
    return b.scene("object", 0, textureless, {"half": (hx, hy), "top": top})


def _street(rng, textureless: bool) -> Scene:
    b = _Builder(rng)
    L = rng.uniform(26, 34)
    b.add("ground", b.material(rng.uniform(1.5, 3.0), sat=(0.0, 0.3), val=(0.3, 0.7)),
          quad((-L / 2 - 4, -10, 0), (L + 8, 0, 0), (0, 22, 0)), flat=True)
    b.add("curb", b.material(rng.uniform(0.8, 1.5), sat=(0.0, 0.2)),
          box((L + 8, 0.6, 0.15), (0, 2.1, 0.075)), flat=True)
    x, facades = -L / 2, []
    while x < L / 2:
        w = rng.uniform(3.0, 6.0)
        facades.append((x, w, rng.uniform(3.0, 10.0), 3.0 + rng.uniform(-0.8, 0.8),
                        np.radians(rng.uniform(-12, 12))))
        x += w + rng.uniform(0.0, 1.2)
    plain = int(rng.integers(len(facades) // 3, 2 * len(facades) // 3 + 1))  # drawn always: same scene
    plain = plain if textureless else -1
    for i, (x0, w, hgt, y0, yaw) in enumerate(facades):
        depth = 4.0
        R = _rot_z(yaw)
        front = np.array([x0 + w / 2, y0, 0.0])  # yaw turns the building about its front centre
        centre = front + R @ np.array([0, depth / 2, hgt / 2])
        b.add(f"facade{i}", b.material(rng.uniform(0.8, 2.0), textureless=(i == plain)),
              box((w, depth, hgt), centre, yaw), flat=True)
        wins = []
        storey = rng.uniform(2.4, 3.2)
        cols = max(1, int(w // rng.uniform(1.3, 1.9)))
        ww, wh, out = rng.uniform(0.5, 0.9), rng.uniform(0.8, 1.4), rng.uniform(0.06, 0.25)
        for r_ in range(max(1, int((hgt - 0.8) // storey))):
            for c in range(cols):
                if rng.uniform() < 0.8:
                    local = np.array([-w / 2 + (c + 0.5) * w / cols, -out / 2, (r_ + 0.55) * storey])
                    wins.append(box((ww, out, wh), front + R @ local, yaw))
        if rng.uniform() < 0.7:  # a cornice along the roof line
            cz = rng.uniform(0.2, 0.4)
            wins.append(box((w + 0.2, 0.5, cz), front + R @ np.array([0, 0.0, hgt - cz / 2 + 0.05]), yaw))
        relief = b.material(rng.uniform(0.3, 0.8))  # drawn always (same rng stream either way)
        if wins and i != plain:  # the untextured facade stays a bare wall
            b.add(f"relief{i}", relief, *wins, flat=True)
    return b.scene("street", 0, textureless, {"length": L})


def _room(rng, textureless: bool) -> Scene:
    b = _Builder(rng)
    W, D, H = rng.uniform(8, 12), rng.uniform(6, 9), rng.uniform(2.8, 3.6)
    x0, y0 = -W / 2, -D / 2
    plain = int(rng.integers(0, 4))  # drawn always, so textureless changes only this wall's material
    plain = plain if textureless else -1
    b.add("floor", b.material(rng.uniform(1.0, 2.5)), quad((x0, y0, 0), (W, 0, 0), (0, D, 0)), flat=True)
    b.add("ceiling", b.material(rng.uniform(1.5, 3.0), sat=(0.0, 0.3), val=(0.6, 0.95)),
          quad((x0, y0, H), (0, D, 0), (W, 0, 0)), flat=True)
    walls = [quad((x0, y0, 0), (0, 0, H), (W, 0, 0)), quad((x0 + W, y0, 0), (0, 0, H), (0, D, 0)),
             quad((x0 + W, y0 + D, 0), (0, 0, H), (-W, 0, 0)), quad((x0, y0 + D, 0), (0, 0, H), (0, -D, 0))]
    for i, wall in enumerate(walls):  # normals point into the room
        b.add(f"wall{i}", b.material(rng.uniform(1.0, 2.5), textureless=(i == plain)), wall, flat=True)
    items = []
    for _ in range(int(rng.integers(3, 7))):  # cabinets, shelves, sofas against the walls
        side = int(rng.integers(0, 4))
        fw, fd, fh = rng.uniform(0.8, 2.5), rng.uniform(0.4, 0.9), rng.uniform(0.5, 2.0)
        along = (W if side % 2 == 0 else D) / 2 - fw / 2 - 0.2
        s = rng.uniform(-along, along)
        if side == 0:
            c, yaw = (s, y0 + fd / 2 + 0.02, fh / 2), 0.0
        elif side == 2:
            c, yaw = (s, -y0 - fd / 2 - 0.02, fh / 2), 0.0
        elif side == 1:
            c, yaw = (-x0 - fd / 2 - 0.02, s, fh / 2), np.pi / 2
        else:
            c, yaw = (x0 + fd / 2 + 0.02, s, fh / 2), np.pi / 2
        items.append(box((fw, fd, fh), c, yaw))
    tw, td, th = rng.uniform(1.0, 2.0), rng.uniform(0.7, 1.2), rng.uniform(0.65, 0.8)
    tx, ty = rng.uniform(-0.5, 0.5), rng.uniform(-0.4, 0.4)
    items.append(box((tw, td, th), (tx, ty, th / 2), rng.uniform(0, np.pi)))
    for i, it in enumerate(items):
        b.add(f"furniture{i}", b.material(rng.uniform(0.4, 1.2)), it, flat=True)
    r = rng.uniform(0.2, 0.35)
    b.add("ball", b.material(0.6), sphere(r, (tx, ty, th + r)), flat=False)
    return b.scene("room", 0, textureless, {"size": (W, D, H)})


def make_scene(kind: str = "object", seed: int = 0, textureless: bool = False) -> Scene:
    """A new random scene of ``kind`` (one of KINDS); same (kind, seed, textureless) -> same scene."""
    if kind not in KINDS:
        raise GomvsError(f"unknown scene kind '{kind}'; choose one of {', '.join(KINDS)}")
    # textureless is not in the seed: the same seed gives the same scene with one surface made plain
    rng = np.random.default_rng([KINDS.index(kind), int(seed)])
    scene = {"object": _object, "street": _street, "room": _room}[kind](rng, textureless)
    scene.seed = int(seed)
    return scene
