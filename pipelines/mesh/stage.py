"""The mesh stage: WS/fused.ply -> WS/mesh.ply (trimmed screened Poisson) + WS/mesh/preview.png.

Keyed by its options and the fuse key, so a changed fusion option remeshes and a changed mesh
option redoes nothing upstream. The surface method itself is :func:`.poisson.surface`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from .. import log
from ..errors import GomvsError
from ..io import atomic_save, read_cam
from ..workspace import StageResult, Workspace, exclusive
from .poisson import SurfaceParams, surface


@dataclass
class MeshConf(SurfaceParams):
    """Options of `gomvs mesh`: the method's parameters, in the cache key as they act."""

    def options(self) -> dict:
        opts = asdict(self)
        if self.vis_free == 0:  # the free-space test is off: its tolerances are not read (review 8, item 3)
            opts["vis_rel"], opts["vis_conf"] = SurfaceParams.vis_rel, SurfaceParams.vis_conf
        return opts


def write_mesh(path, vertices: np.ndarray, triangles: np.ndarray, colors: np.ndarray | None,
               normals: np.ndarray | None) -> None:
    """Binary little-endian PLY mesh: float32 x y z (not double: ETH3D and some viewers read
    doubles as zeros), uchar red green blue, float32 nx ny nz, int32 face vertex_indices."""
    from plyfile import PlyData, PlyElement

    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    if normals is not None:
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    vert = np.empty(len(vertices), fields)
    vert["x"], vert["y"], vert["z"] = np.asarray(vertices, np.float32).T
    if colors is not None:
        vert["red"], vert["green"], vert["blue"] = np.asarray(colors, np.uint8).T
    if normals is not None:
        vert["nx"], vert["ny"], vert["nz"] = np.asarray(normals, np.float32).T
    face = np.empty(len(triangles), [("vertex_indices", "<i4", (3,))])
    face["vertex_indices"] = triangles
    data = PlyData([PlyElement.describe(vert, "vertex"), PlyElement.describe(face, "face")], byte_order="<")
    atomic_save(path, lambda p: data.write(str(p)))


def _preview_camera(ws: Workspace, stats_views: list[int] | None):
    """The camera of the first view fused (the fuse preview's), at its image size."""
    import cv2

    ids = stats_views or ws.view_ids()
    cam = read_cam(ws.cam_path(ids[0]))
    img = cv2.imread(str(ws.image_path(ids[0])), cv2.IMREAD_UNCHANGED)
    hw = img.shape[:2] if img is not None else (int(2 * cam.K[1, 2] + 1), int(2 * cam.K[0, 2] + 1))
    return cam, hw


def depth_views(ws: Workspace, conf: MeshConf):
    """The workspace's depth views for the view tests (a fresh pass per call), or None when they are off."""
    from .visibility import workspace_views

    if conf.vis_free <= 0:
        return None
    return lambda: workspace_views(ws, conf.vis_conf)


@exclusive
def run(ws: Workspace, conf: MeshConf | None = None, force: bool = False) -> StageResult:
    """The mesh stage: WS/fused.ply -> WS/mesh.ply and WS/mesh/preview.png; ran or cached."""
    from ..io import read_ply
    from .render import mesh_png

    conf = conf or MeshConf()
    timer = log.Timer()
    if conf.simplify is not None and conf.simplify < 4:
        raise GomvsError(f"--simplify {conf.simplify}: give a triangle budget of at least 4")
    if conf.depth is not None and not 3 <= conf.depth <= 14:
        raise GomvsError(f"--depth {conf.depth}: the octree depth must be between 3 and 14")
    if not conf.trim_cells > 0:  # 0 trims every vertex, and the edge split would multiply the mesh first
        raise GomvsError(f"--trim-cells {conf.trim_cells}: give a positive radius in cells (default 1.5)")
    if not 0 <= conf.trim_normals <= 1:  # a mean |cos|: above 1 would drop every triangle
        raise GomvsError(f"--trim-normals {conf.trim_normals}: give a mean |cos| between 0 (off) and 1")
    if conf.vis_free < 0 or not 0 < conf.vis_rel < 1 or not 0 <= conf.vis_conf <= 1:
        raise GomvsError(f"--vis-free {conf.vis_free} --vis-rel {conf.vis_rel} --vis-conf {conf.vis_conf}: "
                         "give a view count >= 0 (0 = off), a relative depth tolerance between 0 and 1 "
                         "(0.005 = 0.5 % of depth) and a confidence between 0 and 1")
    fuse_key = ws.require_key("fuse", f"there is no fused cloud to mesh; run `gomvs fuse -w {ws.root}` first")
    if not ws.fused_path.exists():
        raise GomvsError(f"{ws.fused_path}: missing although fusion ran; run `gomvs fuse -w {ws.root} "
                         "--force`")
    stage = ws.begin("mesh", conf.options(), {"fuse": fuse_key}, force)
    if stage is None:
        log.summary("mesh", "cached", timer.elapsed, str(ws.root / "mesh.ply"))
        return ws.hit("mesh")
    cloud = read_ply(ws.fused_path)
    if "normals" not in cloud:
        raise GomvsError(f"{ws.fused_path}: the cloud has no normals (nx ny nz), which Poisson needs; "
                         f"rerun `gomvs fuse -w {ws.root} --force` (it writes them)")
    if len(cloud["xyz"]) < 100:
        raise GomvsError(f"{ws.fused_path}: only {len(cloud['xyz'])} points, too few for a surface; "
                         "fuse more views or loosen the fusion thresholds")
    with log.status(f"meshing {len(cloud['xyz']):,} points (screened Poisson)"):
        m = surface(cloud["xyz"], cloud["normals"], cloud.get("rgb"), conf, views=depth_views(ws, conf))
    del cloud
    if len(m["triangles"]) == 0:
        # Name only the trims that are on, each in the direction that keeps more surface.
        loosen = [f"raise --trim-cells (now {conf.trim_cells})"]
        if conf.density_drop > 0:
            loosen.append(f"raise --density-drop (now {conf.density_drop}) or set it to 0 (off)")
        if conf.vis_free > 0:
            loosen.append(f"raise --vis-free (now {conf.vis_free}) or set it to 0 (off)")
        raise GomvsError(f"{ws.fused_path}: the trimmed surface is empty; {', or '.join(loosen)}")
    write_mesh(stage.out("mesh.ply"), m["vertices"], m["triangles"], m["colors"], m["vertex_normals"])
    cam, hw = _preview_camera(ws, (ws.manifest("fuse") or {}).get("options", {}).get("views"))
    mesh_png(stage.out("mesh", "preview.png"), m["vertices"], m["triangles"], m["colors"], cam.K,
             cam.extrinsic, hw)
    stats = m["stats"]
    stats["seconds_total"] = round(timer.elapsed, 2)
    result = stage.commit({"stats": stats})
    s = stats
    log.summary("mesh", f"{s['triangles']:,} triangles, octree depth {s['depth']} (cell {s['cell']:.3g}) "
                f"from {s['points']:,} points", timer.elapsed, str(ws.root / "mesh.ply"))
    return result
