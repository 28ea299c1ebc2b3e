"""Open3D's screened Poisson solve, multi-threaded in a child process, single-threaded as the fallback.

Open3D's threaded Poisson crashes at random (a segfault inside PoissonRecon: isl-org/Open3D#6828,
#7229; more often on a loaded machine), and a segfault would take the whole gomvs process with it.
So the threaded solve runs in a child process: if the child dies, the solve is redone on one thread
in this process (the path that has not been seen to crash), which costs time, never the result.

``poisson(xyz, normals, rgb, depth, threads) -> (vertices, triangles, colors, density)``:
xyz/normals [N,3] f64, rgb [N,3] f64 in 0..1 or None; vertices [V,3] f64, triangles [T,3] i32,
colors [V,3] f64 0..1 or None, density [V] f64 (Poisson's per-vertex sample depth).
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from .. import log

SCALE = 1.1  # Open3D's box padding around the points (the cell size formula elsewhere uses it too)


def _solve(xyz, normals, rgb, depth: int, threads: int):
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
    pcd.normals = o3d.utility.Vector3dVector(normals)
    if rgb is not None:
        pcd.colors = o3d.utility.Vector3dVector(rgb)
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        mesh, dens = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(
            pcd, depth=depth, scale=SCALE, linear_fit=False, n_threads=threads)
    colors = np.asarray(mesh.vertex_colors) if rgb is not None else None
    return (np.asarray(mesh.vertices), np.asarray(mesh.triangles, np.int32),
            colors if colors is not None and len(colors) else None, np.asarray(dens))


def cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def _threaded(xyz, normals, rgb, depth: int, threads: int) -> tuple | None:
    """The solve in a fresh interpreter (`python -m pipelines.mesh.solve DIR DEPTH THREADS`), arrays
    passed as .npy files; None when it died. A subprocess rather than multiprocessing: spawn would
    re-run the caller's main script, fork would inherit the caller's OpenMP/torch threads broken."""
    with tempfile.TemporaryDirectory(prefix="gomvs-poisson-") as tmp:
        d = Path(tmp)
        for name, a in (("xyz", xyz), ("normals", normals), ("rgb", rgb)):
            if a is not None:
                np.save(d / f"{name}.npy", a)
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(
            [str(Path(__file__).resolve().parents[2]), *filter(None, [os.environ.get("PYTHONPATH")])]))
        proc = subprocess.run([sys.executable, "-m", "pipelines.mesh.solve", tmp, str(depth), str(threads)],
                              env=env, capture_output=True, text=True)
        if proc.returncode != 0 or not (d / "out.npz").exists():
            why = f"signal {-proc.returncode}" if proc.returncode < 0 else f"exit code {proc.returncode}"
            tail = proc.stderr.strip().splitlines()[-1:] if proc.stderr else []
            log.warn(f"threaded Poisson died ({why}{': ' + tail[0] if tail else ''}; Open3D's known crash, "
                     "isl-org/Open3D#6828); solving again on one thread")
            return None
        with np.load(d / "out.npz") as f:
            return f["vertices"], f["triangles"], (f["colors"] if "colors" in f else None), f["density"]


def poisson(xyz: np.ndarray, normals: np.ndarray, rgb: np.ndarray | None, depth: int,
            threads: int | None = None) -> tuple:
    """Screened Poisson of an oriented cloud (see the module doc); threads None = every core."""
    threads = cores() if threads is None else int(threads)
    if threads > 1 and (out := _threaded(xyz, normals, rgb, depth, threads)) is not None:
        return out
    return _solve(xyz, normals, rgb, depth, 1)


def _main(argv: list[str]) -> None:
    d, depth, threads = Path(argv[0]), int(argv[1]), int(argv[2])
    rgb = np.load(d / "rgb.npy") if (d / "rgb.npy").exists() else None
    v, t, c, dens = _solve(np.load(d / "xyz.npy"), np.load(d / "normals.npy"), rgb, depth, threads)
    arrays = dict(vertices=v, triangles=t, density=dens, **({"colors": c} if c is not None else {}))
    np.savez(d / "out.tmp.npz", **arrays)
    os.replace(d / "out.tmp.npz", d / "out.npz")  # whole or absent: a crash while writing is a crash


if __name__ == "__main__":
    _main(sys.argv[1:])


__all__ = ["SCALE", "cores", "poisson"]
