"""A trimmed, coloured surface from an oriented point cloud (screened Poisson, Open3D).

``surface(xyz, normals, rgb, conf)`` is the whole method, as array functions:

1. Scale. The typical point spacing (median nearest-neighbour distance) and the robust extent
   of the cloud fix the octree depth, so the finest Poisson cell is about ``cell_spacings``
   point spacings: finer cells fit the noise and cost time, coarser ones lose detail.
2. Thin. Points are averaged per voxel of one cell (position, normal, colour): Poisson cannot
   resolve below its cell (it wants ~1.5 samples per finest node), and averaging also lowers the
   noise, so a 5 M-point cloud shrinks to what the octree can use.
3. Screened Poisson (Kazhdan & Hoppe 2013, via Open3D), point normals as fused.
4. Trim. Poisson closes every surface, so it invents sheets where no view looked. Vertices whose
   Poisson density (the octree depth of the samples that support them) is ``density_drop`` levels
   below the median go (a relative test: a fixed quantile would always cut that share, even off a
   fully seen surface), and so does every vertex farther than ``trim_cells`` cells from the nearest
   input point (the real
   cloud, not the thinned one); then pieces with fewer than ``min_piece`` triangles.
5. Optional quadric decimation to a triangle budget.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import log


@dataclass
class SurfaceParams:
    """The method's knobs (MeshConf carries them and records them in the manifest)."""

    depth: int | None = None
    """Octree depth; None = from the scene's scale (point spacing and extent)."""
    min_depth: int = 5
    max_depth: int = 10
    """Bounds on the automatic depth (10: 1024 cells across; memory grows ~4x per level)."""
    cell_spacings: float = 2.0
    """Finest Poisson cell in point spacings (automatic depth)."""
    density_drop: float = 2.0
    """Drop vertices whose Poisson density is this many octree levels below the median (support
    ~4x sparser than typical); 0 = no density trim."""
    trim_cells: float = 1.5
    """Drop vertices farther than this many cells from the nearest input point."""
    min_piece: int = 10
    """Drop connected pieces with fewer triangles than this (specks left by the trims)."""
    simplify: int | None = None
    """Triangle budget (quadric decimation); None = keep Poisson's resolution."""


def point_spacing(xyz: np.ndarray, tree, samples: int = 20_000, seed: int = 0) -> float:
    """Median distance from a point to its nearest neighbour (over a random sample of points)."""
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(xyz), min(samples, len(xyz)), replace=False)
    d, _ = tree.query(xyz[pick], k=2)
    return float(np.median(d[:, 1]))


def robust_box(xyz: np.ndarray, q: float = 0.001) -> tuple[np.ndarray, np.ndarray]:
    """The box holding all but the outer ``q`` of points per axis, grown by 5 %: far outliers
    would otherwise stretch the octree and waste its resolution on empty space."""
    lo, hi = np.quantile(xyz[:: max(1, len(xyz) // 200_000)], [q, 1 - q], axis=0)
    pad = 0.05 * (hi - lo).max()
    return lo - pad, hi + pad


def octree_depth(extent: float, spacing: float, p: SurfaceParams) -> int:
    """Depth whose finest cell (Open3D pads the box by scale 1.1) is ~cell_spacings spacings."""
    if p.depth is not None:
        return int(p.depth)
    want = 1.1 * extent / max(p.cell_spacings * spacing, 1e-12)
    return int(np.clip(np.ceil(np.log2(max(want, 2.0))), p.min_depth, p.max_depth))


def surface(xyz: np.ndarray, normals: np.ndarray, rgb: np.ndarray | None, p: SurfaceParams) -> dict:
    """Screened Poisson surface of an oriented cloud, trimmed to where the points are.

    xyz [N,3] float, normals [N,3] (unit, any orientation consistent with the outside), rgb [N,3]
    uint8 or None. Returns dict(vertices [V,3] f32, triangles [T,3] i32, colors [V,3] u8 or None,
    vertex_normals [V,3] f32, stats) where stats holds the scale, depth and what each trim removed.
    """
    import open3d as o3d
    from scipy.spatial import cKDTree

    timer = log.Timer()
    seconds: dict[str, float] = {}

    def lap(name: str) -> None:
        seconds[name] = round(timer.elapsed - sum(seconds.values()), 3)

    xyz = np.asarray(xyz, np.float64)
    lo, hi = robust_box(xyz)
    inside = np.all((xyz >= lo) & (xyz <= hi), axis=1)
    keep = (lambda a: a) if inside.all() else (lambda a: a[inside])  # copy only when there are outliers
    pts = keep(xyz)
    tree = cKDTree(pts)
    spacing = point_spacing(pts, tree)
    del tree  # rebuilt for the trim: at 5 M points it is ~0.4 GB that Poisson's octree need not sit beside
    extent = float((hi - lo).max())
    depth = octree_depth(extent, spacing, p)
    cell = 1.1 * extent / 2 ** depth
    lap("scale")

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pcd.normals = o3d.utility.Vector3dVector(np.asarray(keep(normals), np.float64))
    if rgb is not None:
        pcd.colors = o3d.utility.Vector3dVector(np.asarray(keep(rgb), np.float64) / 255.0)
    if spacing < cell / 2:
        pcd = pcd.voxel_down_sample(cell)
    n_used = len(pcd.points)
    lap("thin")

    # One thread: Open3D's multi-threaded Poisson segfaults at random (isl-org/Open3D#6828; seen
    # here too), and a crash would cost the user the whole stage.
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        mesh, dens = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(
            pcd, depth=depth, scale=1.1, linear_fit=False, n_threads=1)
    del pcd
    dens = np.asarray(dens)
    v_poisson, t_poisson = len(mesh.vertices), len(mesh.triangles)
    lap("poisson")

    tree = cKDTree(pts)  # distances to the real points, not the thinned ones
    verts = np.asarray(mesh.vertices)
    far = tree.query(verts, k=1, distance_upper_bound=p.trim_cells * cell)[0] > p.trim_cells * cell
    sparse = dens < np.median(dens) - p.density_drop if p.density_drop > 0 else np.zeros_like(far)
    mesh.remove_vertices_by_mask(far | sparse)
    if p.min_piece > 0 and len(mesh.triangles):
        piece, size, _ = mesh.cluster_connected_triangles()
        piece, size = np.asarray(piece), np.asarray(size)
        mesh.remove_triangles_by_mask(size[piece] < p.min_piece)
        mesh.remove_unreferenced_vertices()
    t_trimmed = len(mesh.triangles)
    lap("trim")

    if p.simplify and len(mesh.triangles) > p.simplify:
        mesh = mesh.simplify_quadric_decimation(int(p.simplify))
        mesh.remove_unreferenced_vertices()
    mesh.remove_degenerate_triangles()
    mesh.compute_vertex_normals()
    lap("simplify")

    colors = np.asarray(mesh.vertex_colors)
    out = dict(
        vertices=np.asarray(mesh.vertices, np.float32),
        triangles=np.asarray(mesh.triangles, np.int32),
        colors=(np.clip(colors * 255 + 0.5, 0, 255).astype(np.uint8) if rgb is not None and len(colors) else None),
        vertex_normals=np.asarray(mesh.vertex_normals, np.float32),
    )
    out["stats"] = dict(
        points=int(len(xyz)), points_outside_box=int((~inside).sum()), points_used=int(n_used),
        spacing=spacing, extent=extent, depth=depth, cell=cell,
        poisson_vertices=v_poisson, poisson_triangles=t_poisson,
        trimmed_far=int(far.sum()), trimmed_sparse=int((sparse & ~far).sum()), triangles_after_trim=t_trimmed,
        vertices=len(out["vertices"]), triangles=len(out["triangles"]), seconds=seconds)
    return out
