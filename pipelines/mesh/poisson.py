"""A trimmed, coloured surface from an oriented point cloud (screened Poisson, Open3D).

``surface(xyz, normals, rgb, conf)`` is the whole method, as array functions:

1. Scale. The typical point spacing (median nearest-neighbour distance) and the robust extent
   of the cloud fix the octree depth, so the finest Poisson cell is about ``cell_spacings``
   point spacings: finer cells fit the noise and cost time, coarser ones lose detail.
2. Thin. Points are averaged per voxel of one cell (position, normal, colour): Poisson cannot
   resolve below its cell (it wants ~1.5 samples per finest node), and averaging also lowers the
   noise, so a 5 M-point cloud shrinks to what the octree can use.
3. Screened Poisson (Kazhdan & Hoppe 2013, via Open3D), point normals as fused.
4. Trim. Poisson closes every surface, so it invents sheets where no view looked. With
   ``density_drop``, vertices whose Poisson density (the octree depth of the samples that support
   them) is that many levels below the median go (a relative test: a fixed quantile would always
   cut that share, even off a fully seen surface; off by default), and so does every vertex farther than
   ``trim_cells`` cells from the nearest input point (what Poisson got: the points or their per-cell
   averages), after Poisson's edges longer than that radius are split (its octree is coarse where points are
   sparse, and a vertex test on triangles several cells wide would drop the surface through those points);
   with ``trim_spacings`` a point in a sparse part also keeps surface out to its own sample spacing (more
   complete, and more invented surface where the sparse points are wrong: off by default); with
   ``trim_normals`` also every vertex whose surface the nearby points' fused normals do not agree with (mean
   |cos| below it: surface bridged across points that face elsewhere, or a patch of scattered
   normals); then, if asked, pieces with fewer than ``min_piece`` triangles.
5. Optional quadric decimation to a triangle budget.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import log
from .visibility import Views


@dataclass
class SurfaceParams:
    """The method's knobs (MeshConf carries them and records them in the manifest)."""

    depth: int | None = None
    """Octree depth; None = from the scene's scale (point spacing and extent)."""
    min_depth: int = 5
    max_depth: int = 10
    """Bounds on the automatic depth (10: 1024 cells across; memory grows ~4x per level)."""
    max_cells: int = 1_000_000
    """Budget of occupied finest cells (the solve's time and memory follow them): a cloud that
    fills more at the depth its scale asks for is meshed one level coarser, and so on."""
    cell_spacings: float = 1.0
    """Finest Poisson cell at most this many sample spacings (automatic depth): ~1 sample per cell."""
    density_drop: float = 0.0
    """Drop vertices whose Poisson density is this many octree levels below the median (support
    ~4x sparser than typical at 2, the value before); 0 = no density trim (the default): with the
    edge split the distance trim already keeps surface only within 1.5 cells of a point, and the
    density trim cut the surface through sparse right points (object:61 640x480: of the seen GT
    only the cloud covered, the untrimmed Poisson covered 72 %, the density trim alone kept 9 %)."""
    trim_cells: float = 1.5
    """Drop vertices farther than this many cells from the nearest input point."""
    trim_split: bool = True
    """Before the distance trim, split every Poisson edge longer than the trim radius (midpoints,
    colours and densities interpolated), so the trim decides at that resolution. Where points are
    sparse Poisson's octree is coarse and its triangles span several cells: a point's ball then
    holds no vertex, and the surface through it went with its far vertices (object:71 320x240:
    57 % of the sparse points next to GT only the cloud covered had no vertex within 1.5 cells,
    though the surface passed 4 mm from them). False = trim Poisson's vertices as they come."""
    trim_spacings: float = 0.0
    """Where the points are sparser than the cell, a point also keeps surface within this many of
    its local sample spacings (1/sqrt of the density around it, from its 8th neighbour), up to
    ``trim_max_cells`` cells; 0 = the fixed radius only."""
    trim_max_cells: float = 4.0
    trim_normals: float = 0.0
    """Drop vertices where the fused points within ``normal_cells`` cells agree with the surface's
    normal by less than this mean |cos| (0.7: ~45 degrees); 0 = off."""
    normal_cells: float = 3.0
    min_piece: int = 0
    """Drop connected pieces with fewer triangles than this (specks left by the trims); 0 = keep
    them: a speck is the surface around a lone fused point, mostly right (object:51 320x240: the
    seen GT that only the cloud covered lies 14 mm from such points, whose own error is 5.6 mm;
    dropping specks under 10 triangles cost 2.5 points of completeness for 0.07 % of far area)."""
    vis_free: int = 0
    """Drop a vertex when at least this many views saw through it (it lies in front of their
    confident depth by more than ``vis_rel``: space those views saw empty) and more of them did so
    than saw a surface there; 0 = off. Needs the views (the stage passes the workspace's)."""
    vis_rel: float = 0.005
    """Relative depth tolerance of the view tests (the depth maps' median error is ~0.5 % of depth)."""
    vis_conf: float = 0.4
    """Depth pixels with confidence below this say nothing in the view tests (fusion's default)."""
    simplify: int | None = None
    """Triangle budget (quadric decimation); None = keep Poisson's resolution."""


def point_spacing(xyz: np.ndarray, tree, samples: int = 20_000, k: int = 8, seed: int = 0) -> float:
    """Typical distance between surface samples, 1/sqrt(density), from the median distance r_k to
    the k-th neighbour: a surface with density rho holds k = rho * pi * r_k^2 points within r_k.

    Not the nearest-neighbour distance: fused clouds come in clumps (each view that agrees on a
    patch emits nearly the same averaged point), so the nearest neighbour is often a twin and its
    distance says little about how far apart the patches are."""
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(xyz), min(samples, len(xyz)), replace=False)
    kk = min(k, len(xyz) - 1)
    d, _ = tree.query(xyz[pick], k=kk + 1, workers=-1)
    return float(np.median(d[:, kk]) * np.sqrt(np.pi / kk))


def robust_box(xyz: np.ndarray, q: float = 0.001) -> tuple[np.ndarray, np.ndarray]:
    """The box holding all but the outer ``q`` of points per axis, grown by 5 %: far outliers
    would otherwise stretch the octree and waste its resolution on empty space."""
    lo, hi = np.quantile(xyz[:: max(1, len(xyz) // 200_000)], [q, 1 - q], axis=0)
    pad = 0.05 * (hi - lo).max()
    return lo - pad, hi + pad


def octree_depth(extent: float, spacing: float, p: SurfaceParams) -> int:
    """The coarsest depth whose finest cell (Open3D pads the box by scale 1.1) is at most
    ``cell_spacings`` sample spacings."""
    if p.depth is not None:
        return int(p.depth)
    want = 1.1 * extent / max(p.cell_spacings * spacing, 1e-12)
    return int(np.clip(np.ceil(np.log2(max(want, 2.0))), p.min_depth, p.max_depth))


def voxel_average(xyz: np.ndarray, normals: np.ndarray, rgb: np.ndarray | None, lo: np.ndarray, cell: float,
                  weight: np.ndarray | None = None):
    """Points averaged per cubic voxel of side ``cell`` (grid anchored at ``lo``).

    xyz [N,3] f64, normals [N,3], rgb [N,3] or None, weight [N] (points each input stands for) or
    None. Returns (xyz [M,3] f64, normals [M,3] f64 unit, rgb [M,3] f64 0..255 or None, count [M]
    f64 = the summed weight per voxel). numpy, not Open3D's voxel_down_sample: one sort instead of
    a hash map of per-voxel lists (5 M points: ~2 s of CPU instead of ~20), and it keeps the counts.
    """
    q = np.floor((xyz - lo) / cell).astype(np.int64)
    q -= q.min(0)
    dims = q.max(0) + 1
    key = (q[:, 0] * dims[1] + q[:, 1]) * dims[2] + q[:, 2]
    _, inv, n = np.unique(key, return_inverse=True, return_counts=True)
    w = np.ones(len(xyz)) if weight is None else np.asarray(weight, np.float64)
    count = np.bincount(inv, w, len(n))

    def mean(a):
        return (np.stack([np.bincount(inv, w * a[:, i], len(n)) for i in range(a.shape[1])], 1)
                / count[:, None])

    nrm = mean(np.asarray(normals, np.float64))
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
    return mean(xyz), nrm, (mean(np.asarray(rgb, np.float64)) if rgb is not None else None), count


def surface(xyz: np.ndarray, normals: np.ndarray, rgb: np.ndarray | None, p: SurfaceParams,
            threads: int | None = None, views: Views | None = None) -> dict:
    """Screened Poisson surface of an oriented cloud, trimmed to where the points are.

    xyz [N,3] float, normals [N,3] (unit, any orientation consistent with the outside), rgb [N,3]
    uint8 or None; threads for the solve (None = every core; not part of the result's definition);
    views: a callable giving a fresh pass over the depth views (visibility.DepthView), needed when
    ``vis_free`` is on.
    Returns dict(vertices [V,3] f32, triangles [T,3] i32, colors [V,3] u8 or None,
    vertex_normals [V,3] f32, stats) where stats holds the scale, depth and what each trim removed.
    """
    from scipy.spatial import cKDTree

    from .solve import SCALE, poisson

    timer = log.Timer()
    seconds: dict[str, float] = {}

    def lap(name: str) -> None:
        seconds[name] = round(timer.elapsed - sum(seconds.values()), 3)

    xyz = np.asarray(xyz, np.float64)
    lo, hi = robust_box(xyz)
    inside = np.all((xyz >= lo) & (xyz <= hi), axis=1)
    keep = (lambda a: a) if inside.all() else (lambda a: a[inside])  # copy only when there are outliers
    pts = keep(xyz)
    step = max(1, len(pts) // 500_000)  # a tree of every step-th point: sqrt(step) times the spacing
    sub = pts[::step]
    spacing = point_spacing(sub, cKDTree(sub)) / np.sqrt(len(pts) / len(sub))
    extent = float((hi - lo).max())
    depth = wanted = octree_depth(extent, spacing, p)
    lap("scale")

    # Occupied finest cells; while there are more than the budget, go one level coarser (4x fewer
    # cells on a surface; the solve's time and memory follow them). Points are averaged per cell
    # only where the cloud is denser than the cell (> ~4 per cell): Poisson resolves nothing finer,
    # and the average lowers the noise; a sparser cloud goes in as it is (averaging its ~1 point
    # per cell across corners would only blur them).
    cell = SCALE * extent / 2 ** depth
    tx, tn, tc, count = voxel_average(pts, keep(normals), keep(rgb) if rgb is not None else None, lo, cell)
    while p.depth is None and len(tx) > p.max_cells and depth > p.min_depth:
        depth -= 1
        cell = SCALE * extent / 2 ** depth
        tx, tn, tc, count = voxel_average(tx, tn, tc, lo, cell, weight=count)
    if spacing >= cell / 2:
        tx, tn, tc = pts, np.asarray(keep(normals), np.float64), keep(rgb) if rgb is not None else None
    lap("thin")

    verts, tris, vcol, dens = poisson(tx, tn, tc / 255.0 if tc is not None else None, depth, threads)
    v_poisson, t_poisson = len(verts), len(tris)
    lap("poisson")

    # Trim against what Poisson was given: the points, or their per-cell averages (each within a
    # cell's diagonal of the points it stands for; a k-d tree of all 5 M points would cost more).
    tree = cKDTree(tx)
    if p.trim_split:
        # the widest a point keeps
        reach = max(p.trim_cells, p.trim_max_cells if p.trim_spacings > 0 else 0) * cell
        # never finer than a cell: a small radius would multiply the mesh
        verts, tris, vcol, dens = _split_long_edges(verts, tris, vcol, dens, max(p.trim_cells, 1.0) * cell,
                                                    tree, reach)
    v_split = len(verts) - v_poisson
    far = _far_from_points(verts, tx, cell, p, tree)
    sparse = dens < np.median(dens[:v_poisson]) - p.density_drop if p.density_drop > 0 else np.zeros_like(far)
    drop, seen_through = far | sparse, 0
    if p.vis_free > 0:
        drop, seen_through = _seen_through(verts, drop, views, p)
    mesh = _o3d_mesh(verts, tris, vcol)
    mesh.remove_vertices_by_mask(drop)
    askew = 0
    if p.trim_normals > 0 and len(mesh.triangles):
        # on the trimmed surface: its vertex normals no longer lean towards cut-away sheets
        mesh.compute_vertex_normals()
        bad = _normal_agreement(np.asarray(mesh.vertices), np.asarray(mesh.vertex_normals), pts,
                                keep(normals), p.normal_cells * cell) < p.trim_normals
        mesh.remove_vertices_by_mask(bad)
        askew = int(bad.sum())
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
        colors=(np.clip(colors * 255 + 0.5, 0, 255).astype(np.uint8) if rgb is not None and len(colors)
                else None),
        vertex_normals=np.asarray(mesh.vertex_normals, np.float32),
    )
    out["stats"] = dict(
        points=int(len(xyz)), points_outside_box=int((~inside).sum()), points_used=int(len(tx)),
        spacing=spacing, extent=extent, depth=depth, depth_from_scale=wanted, cell=cell,
        poisson_vertices=v_poisson, poisson_triangles=t_poisson, split_vertices=v_split,
        trimmed_far=int(far.sum()), trimmed_sparse=int((sparse & ~far).sum()), trimmed_askew=askew,
        trimmed_seen_through=seen_through,
        triangles_after_trim=t_trimmed,
        vertices=len(out["vertices"]), triangles=len(out["triangles"]), seconds=seconds)
    return out


def _seen_through(verts: np.ndarray, drop: np.ndarray, views: Views | None, p: SurfaceParams):
    """The trims' verdict [V] bool (True = drop) with the free-space test added: (drop, how many
    vertices it added). A vertex goes when at least ``vis_free`` views saw through it and more
    views saw through it than saw surface there (one wrong depth map must not carve a surface the
    others see)."""
    from .visibility import evidence

    if views is None:
        raise ValueError("vis_free needs the depth views (surface(..., views=...))")
    left = np.flatnonzero(~drop)  # only what the other trims keep: the rest goes anyway
    support, through = evidence(verts[left], views(), p.vis_rel)
    gone = np.zeros_like(drop)
    gone[left[(through >= p.vis_free) & (through > support)]] = True
    return drop | gone, int(gone.sum())


def _split_long_edges(verts: np.ndarray, tris: np.ndarray, colors: np.ndarray | None, dens: np.ndarray,
                      length: float, tree=None, reach: float = 0.0, rounds: int = 8):
    """Split every edge longer than ``length`` at its midpoint until none is (at most ``rounds``
    halvings). Per edge, not per triangle, so both triangles on an edge split it and the mesh stays
    conforming (no T-junctions): a triangle with 1, 2 or 3 split edges becomes 2, 3 or 4.
    With ``tree`` (a k-d tree of the trim's points), only triangles some point is within ``reach``
    of are split: the others lie wholly beyond the trim, go whole, and are not worth refining
    (Poisson's closing sheets far from the points are its largest triangles); so a T-junction can
    only face a triangle the trim removes.
    verts [V,3], tris [T,3], colors [V,3] or None, dens [V] -> the same, with new vertices appended
    (colours and densities the mean of the edge's ends); untouched triangles come first, in order."""
    verts = np.asarray(verts, np.float64)
    active = np.asarray(tris, np.int64)  # triangles that may still need splitting
    done = []  # triangles that never will: short edges, or beyond the trim
    attrs = ([np.asarray(dens, np.float64)[:, None]]
             + ([np.asarray(colors, np.float64)] if colors is not None else []))
    for _ in range(rounds):
        e = np.stack([active, np.roll(active, -1, axis=1)], 2)  # [T,3,2]: edge j joins corner j and j+1
        long_ = np.linalg.norm(verts[e[..., 0]] - verts[e[..., 1]], axis=2) > length  # [T,3]
        hit = long_.any(1)
        if tree is not None and hit.any():
            corners = verts[active[hit]]  # [H,3,3]
            mid_ = corners.mean(1)
            rc = np.linalg.norm(corners - mid_[:, None], axis=2).max(1)  # [H] centre to farthest corner
            d = tree.query(mid_, k=1, distance_upper_bound=reach + rc.max(), workers=-1)[0]
            hit[np.flatnonzero(hit)[~(d <= reach + rc)]] = False
        done.append(active[~hit])
        if not hit.any():
            active = active[:0]
            break
        sub, se, sl = active[hit], e[hit], long_[hit]  # a long edge's near triangles all have it
        key = se.min(2) * len(verts) + se.max(2)  # [S,3] edge id
        uk, inv = np.unique(key[sl], return_inverse=True)
        a, b = uk // len(verts), uk % len(verts)
        mid = np.full(sl.shape, -1, np.int64)
        mid[sl] = len(verts) + inv.ravel()
        verts = np.vstack([verts, 0.5 * (verts[a] + verts[b])])
        attrs = [np.vstack([x, 0.5 * (x[a] + x[b])]) for x in attrs]
        n = sl.sum(1)
        # rotate each triangle so one split edge is edge 0 (one split) or the unsplit one is edge 2 (two)
        r = np.where(n == 2, (np.argmin(sl, 1) + 1) % 3, np.where(n == 1, np.argmax(sl, 1), 0))
        idx = (np.arange(3)[None] + r[:, None]) % 3
        v, m = np.take_along_axis(sub, idx, 1), np.take_along_axis(mid, idx, 1)
        A, B, C, M0, M1, M2 = v[:, 0], v[:, 1], v[:, 2], m[:, 0], m[:, 1], m[:, 2]
        one, two, three = n == 1, n == 2, n == 3
        active = np.vstack([np.stack(t, 1)[w] for w, ts in (
            (one, [(A, M0, C), (M0, B, C)]),
            (two, [(M0, B, M1), (A, M0, M1), (A, M1, C)]),
            (three, [(A, M0, M2), (M0, B, M1), (M2, M1, C), (M0, M1, M2)])) for t in ts])
    tris = np.vstack([*done, active])
    return (verts, tris.astype(np.int32), attrs[1] if colors is not None else None, attrs[0][:, 0])


def _far_from_points(verts: np.ndarray, pts: np.ndarray, cell: float, p: SurfaceParams,
                     tree=None) -> np.ndarray:
    """[V] bool: vertices no point supports. A point supports surface within trim_cells cells, or
    within trim_spacings of its own sample spacing where the points are sparse (up to trim_max_cells
    cells): an isolated point stands for the patch around it, as far as its neighbours are away."""
    from scipy.spatial import cKDTree

    tree = cKDTree(pts) if tree is None else tree
    r0 = p.trim_cells * cell
    if p.trim_spacings <= 0:
        return tree.query(verts, k=1, distance_upper_bound=r0, workers=-1)[0] > r0
    k = min(8, len(pts) - 1)
    dk = tree.query(pts, k=k + 1, workers=-1)[0][:, k]
    reach = np.clip(p.trim_spacings * dk * np.sqrt(np.pi / k), r0, p.trim_max_cells * cell)  # [N]
    d, i = tree.query(verts, k=8, distance_upper_bound=reach.max(), workers=-1)  # [V,8]
    ok = np.isfinite(d)
    return ~np.any(ok & (d <= reach[np.where(ok, i, 0)]), axis=1)


def _normal_agreement(verts: np.ndarray, vnormals: np.ndarray, pts: np.ndarray, normals: np.ndarray,
                      radius: float, k: int = 16, budget: int = 1_000_000) -> np.ndarray:
    """[V] mean |cos| between each vertex normal [V,3] and the fused normals of its (up to k) input
    points within ``radius`` (pts/normals [N,3]; every n-th point when there are more than
    ``budget``: a mean over 16 needs no more); 0 where none is that near. The raw points, not
    the per-cell averages: an average of disagreeing normals hides the disagreement."""
    from scipy.spatial import cKDTree

    step = max(1, len(pts) // budget)
    sub = pts[::step]
    # a copy: normalised below, the caller's array is left as it is
    nsub = np.array(normals[::step], np.float64)
    nsub /= np.maximum(np.linalg.norm(nsub, axis=1, keepdims=True), 1e-12)
    tree, out = cKDTree(sub), np.zeros(len(verts))
    for a in range(0, len(verts), 200_000):  # in chunks: [chunk,k,3] temporaries, not [V,k,3]
        d, i = tree.query(verts[a:a + 200_000], k=k, distance_upper_bound=radius, workers=-1)  # [c,k]
        ok = np.isfinite(d)
        cos = np.abs(np.einsum("vkj,vj->vk", nsub[np.where(ok, i, 0)], vnormals[a:a + 200_000]))
        out[a:a + 200_000] = np.where(ok, cos, 0).sum(1) / np.maximum(ok.sum(1), 1)
    return out


def _o3d_mesh(verts: np.ndarray, tris: np.ndarray, colors: np.ndarray | None):
    import open3d as o3d

    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(verts), o3d.utility.Vector3iVector(tris))
    if colors is not None:
        mesh.vertex_colors = o3d.utility.Vector3dVector(colors)
    return mesh
