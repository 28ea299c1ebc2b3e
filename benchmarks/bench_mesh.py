"""Mesh benchmark: the fused cloud vs the trimmed Poisson mesh against exact GT, and time/memory at 5 M points.

Quality: synthetic scenes (pipelines.synth; object, street, room, several seeds; scenes in metres)
run through the real chain (import -> depth -> fuse -> mesh, training-free depth) and are scored at
2 cm: accuracy = median distance to the GT mesh (cloud: points, mesh: vertices); far = share of
points (cloud) or of surface area (mesh) farther than 2 cm from GT; completeness = share of seen-GT
samples within 2 cm of a cloud point / of the mesh surface. Each line also gives accuracy and far
per unit of area ("/area": cloud points weighted by the area each stands for, mesh by area-uniform
samples; see pipelines.mesh.metrics): a fused cloud is densest where its depth is best, so its
per-point median flatters it against a mesh whose vertices tile the surface evenly. The issue's
targets are flagged on its own figures (ACC/FAR/COMP, upper case = met) and accuracy again per area
(ACC/A).

Scale: `--points N` times `pipelines.mesh.poisson.surface` in a fresh process on N points sampled
from a synthetic scene's surface (3 mm noise, GT normals, colours) and reports wall time and peak
RSS of that process (load average printed beside it: the machine is shared).

    python benchmarks/bench_mesh.py --scenes object:21 street:22 room:23 --size 640 480 --views 12
    python benchmarks/bench_mesh.py --workspaces ws=scene ...   # remesh existing chains of synth scenes
    python benchmarks/bench_mesh.py --workspaces ws=scene --variants '{"trim_cells": 2.25}' '{"max_depth": 12}'
        # + other mesh options on the same clouds (one line each, the stage's mesh.ply is not touched)
    python benchmarks/bench_mesh.py --points 5000000 --repeat 3 --modes default density-trim
    python benchmarks/bench_mesh.py --report WS --repeat 5   # report.html from scratch vs reused pictures
    python benchmarks/bench_mesh.py --screenshot /tmp/report.png --scenes object:5   # + report.html in Chromium
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

TOL = 0.02


def _loadavg() -> str:
    try:
        return Path("/proc/loadavg").read_text().split(" ", 3)[:3].__str__()
    except OSError:
        return "?"


def quality(kind: str, seed: int, size, views: int, root: Path) -> dict:
    from click.testing import CliRunner

    from gomvs_cli.main import cli
    from pipelines.io import read_ply
    from pipelines.mesh import metrics
    from pipelines.synth import render_scene

    scene = root / f"{kind}{seed}"
    if not (scene / "gt" / "scene.json").exists():
        render_scene(scene, kind=kind, views=views, size=size, seed=seed, points=200_000)
    ws = root / f"ws_{kind}{seed}"
    r = CliRunner().invoke(cli, ["reconstruct", str(scene), "-w", str(ws), "--max-size", f"{size[0]}x{size[1]}",
                                 "--mesh"])
    if r.exit_code != 0:
        raise SystemExit(r.output)
    gt, gp = read_ply(scene / "gt" / "mesh.ply"), read_ply(scene / "gt" / "points.ply")["xyz"]
    cloud, mesh = read_ply(ws / "fused.ply"), read_ply(ws / "mesh.ply")
    man = json.loads((ws / "mesh" / "manifest.json").read_text())
    return dict(scene=f"{kind}:{seed}", cloud=metrics.cloud_scores(cloud["xyz"], gt["xyz"], gt["faces"], gp, TOL),
                mesh=metrics.mesh_scores(mesh["xyz"], mesh["faces"], gt["xyz"], gt["faces"], gp, TOL),
                seconds=man["seconds"], peak_rss_mb=man.get("peak_rss_mb"), depth=man["stats"]["depth"], ws=str(ws))


class _ReuseSolves:
    """While scoring one workspace, a variant that changes only the trims hands Poisson the same
    input at the same depth as the stage's mesh did: that solve is reused (keyed by a digest of the
    input and the depth) instead of redone, so variants cost their trims and scoring only."""

    def __enter__(self):
        import hashlib

        import pipelines.mesh.solve as solve

        self.module, self.solve, memo = solve, solve.poisson, {}

        def poisson(xyz, normals, rgb, depth, threads=None):
            key = (hashlib.sha1(np.ascontiguousarray(xyz).tobytes() + np.ascontiguousarray(normals).tobytes())
                   .hexdigest(), int(depth))
            hit = memo.get(key)
            if hit is None or (rgb is not None and hit[2] is None):
                hit = memo[key] = self.solve(xyz, normals, rgb, depth, threads)
            return hit[0], hit[1], (hit[2] if rgb is not None else None), hit[3]

        solve.poisson = poisson
        return self

    def __exit__(self, *exc):
        self.module.poisson = self.solve


def score_workspace(ws: Path, scene: Path, variants: list[dict]) -> dict:
    with _ReuseSolves():
        return _score_workspace(ws, scene, variants)


def _score_workspace(ws: Path, scene: Path, variants: list[dict]) -> dict:
    """Mesh an existing workspace's fused.ply again (the stage, --force) and score cloud and mesh;
    then each variant (MeshConf fields that differ from the defaults) on the same cloud, in memory."""
    from pipelines import mesh as mesh_stage
    from pipelines.io import read_ply
    from pipelines.mesh import metrics
    from pipelines.mesh.poisson import surface
    from pipelines.mesh.stage import depth_views
    from pipelines.workspace import Workspace

    res = mesh_stage.run(Workspace(ws), mesh_stage.MeshConf(), force=True)
    gt, gp = read_ply(scene / "gt" / "mesh.ply"), read_ply(scene / "gt" / "points.ply")["xyz"]
    cloud, mesh = read_ply(ws / "fused.ply"), read_ply(ws / "mesh.ply")
    kind = json.loads((scene / "gt" / "scene.json").read_text())
    pts = (cloud["xyz"], metrics.distance_to_mesh(cloud["xyz"], gt["xyz"], gt["faces"]))  # where errors come from
    out = dict(scene=f"{kind['kind']}:{kind['seed']} {kind['size'][0]}x{kind['size'][1]}",
               cloud=metrics.cloud_scores(cloud["xyz"], gt["xyz"], gt["faces"], gp, TOL),
               mesh=metrics.mesh_scores(mesh["xyz"], mesh["faces"], gt["xyz"], gt["faces"], gp, TOL, cloud=pts),
               seconds=res.manifest["seconds"], peak_rss_mb=res.manifest.get("peak_rss_mb"),
               depth=res.manifest["stats"]["depth"], ws=str(ws), variants=[])
    for v in variants:
        t = time.perf_counter()
        conf = mesh_stage.MeshConf(**v)
        m = surface(cloud["xyz"], cloud["normals"], cloud.get("rgb"), conf,
                    views=depth_views(Workspace(ws), conf))
        out["variants"].append(dict(options=v, seconds=time.perf_counter() - t, depth=m["stats"]["depth"],
                                    mesh=metrics.mesh_scores(m["vertices"], m["triangles"], gt["xyz"], gt["faces"],
                                                             gp, TOL, cloud=pts)))
    return out


def _targets(cloud: dict, mesh: dict) -> str:
    """Which of the issue's three targets a mesh meets against its cloud (upper case = met), then
    the accuracy target compared per unit of area."""
    return " ".join([("ACC" if mesh["accuracy_median"] <= cloud["accuracy_median"] else "acc"),
                     ("FAR" if mesh["far_area"] <= 0.02 else "far"),
                     ("COMP" if mesh["completeness"] >= cloud["completeness"] else "comp"),
                     ("ACC/A" if mesh["accuracy_median_area"] <= cloud["accuracy_median_area"] else "acc/a")])


def _per_area(m: dict, far: bool) -> str:
    """The per-area accuracy (and far share) of a cloud's or a mesh's scores."""
    return f"/area {1000 * m['accuracy_median_area']:.2f} mm" + (f", {100 * m['far_area']:.2f} %" if far else "")


def _sources(m: dict) -> str:
    """Where a mesh's errors come from (mesh_scores with cloud=): the cloud's error at the point nearest
    each vertex, the vertex median weighted like the points (a mesh sampled as densely as the cloud), and the far area that lies on right points (made by the mesher; the rest is on wrong ones)."""
    if "far_area_own" not in m:
        return ""
    return (f"; cloud at the vertices {1000 * m['accuracy_median_cloud_at_vertices']:.2f} mm, vertices weighted like "
            f"the points {1000 * m['accuracy_median_point_weighted']:.2f} mm, far on right points "
            f"{100 * m['far_area_own']:.2f} %")


MODES = {
    # the method as it ships: depth from the scale within the cell budget, threaded solve in a child
    "default": (dict(), None),
    # as landed before: no cell budget (depth 10 at 5 M points), Poisson on one thread in-process
    "single-d10": (dict(max_cells=10 ** 12), 1),
    # the default before the density trim was turned off (2 octree levels below the median)
    "density-trim": (dict(density_drop=2.0), None),
}


def _scale_child(n: int, out: str, mode: str) -> None:
    """In a fresh process: N noisy surface points -> surface(); writes time, CPU time, peak RSS
    and the mesh's scores against the exact GT as JSON."""
    from pipelines.mesh import metrics
    from pipelines.mesh.poisson import SurfaceParams, surface
    from pipelines.synth import make_scene, sample_surface

    scene = make_scene("object", 3)
    xyz, nrm, rgb = sample_surface(scene, n, seed=3)
    xyz += nrm * np.random.default_rng(3).normal(0, 0.003, (n, 1))
    xyz, nrm = xyz.astype(np.float32), nrm.astype(np.float32)
    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    params, threads = MODES[mode]
    t, c = time.perf_counter(), time.process_time()
    m = surface(xyz, nrm, rgb, SurfaceParams(**params), threads=threads)
    sec, cpu = time.perf_counter() - t, time.process_time() - c
    child = resource.getrusage(resource.RUSAGE_CHILDREN)
    gt = sample_surface(scene, 200_000, seed=4)[0]
    pick = np.random.default_rng(0).choice(n, 200_000, replace=False)
    Path(out).write_text(json.dumps(dict(
        points=n, mode=mode, seconds=sec, cpu_seconds=cpu + child.ru_utime + child.ru_stime,
        peak_rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, child_peak_rss_mb=child.ru_maxrss / 1024,
        rss_before_mb=base, stats=m["stats"],
        mesh=metrics.mesh_scores(m["vertices"], m["triangles"], scene.vertices, scene.triangles, gt, TOL, 100_000),
        cloud=metrics.cloud_scores(xyz[pick], scene.vertices, scene.triangles, gt, TOL))))


def scale(n: int, repeat: int, modes: list[str]) -> None:
    runs = {k: [] for k in modes}
    for i in range(repeat):
        for mode in modes:  # alternated, so both see the same machine load
            out = Path(f"/tmp/bench_mesh_scale_{os.getpid()}_{mode}_{i}.json")
            load = _loadavg()
            subprocess.run([sys.executable, __file__, "--_child", str(n), str(out), mode], check=True)
            r = json.loads(out.read_text())
            out.unlink()
            r["load"] = load
            runs[mode].append(r)
            s, me, cl = r["stats"], r["mesh"], r["cloud"]
            print(f"  {mode} run {i + 1}: {r['points']:,} points -> {s['points_used']:,} cells at depth {s['depth']} "
                  f"(scale asked {s['depth_from_scale']}) -> {s['triangles']:,} triangles; {r['seconds']:.1f} s wall, "
                  f"{r['cpu_seconds']:.1f} s CPU, peak RSS {max(r['peak_rss_mb'], r['child_peak_rss_mb']):.0f} MB "
                  f"(input arrays {r['rss_before_mb']:.0f} MB); steps {s['seconds']}; loadavg {load}", flush=True)
            print(f"     accuracy mesh {1000 * me['accuracy_median']:.2f} mm vs points {1000 * cl['accuracy_median']:.2f}"
                  f" mm, far area {100 * me['far_area']:.2f} %, completeness mesh {100 * me['completeness']:.1f} % vs "
                  f"points {100 * cl['completeness']:.1f} %", flush=True)
    for mode, rs in runs.items():
        t = np.median([r["seconds"] for r in rs])
        c = np.median([r["cpu_seconds"] for r in rs])
        m = np.median([max(r["peak_rss_mb"], r["child_peak_rss_mb"]) for r in rs])
        print(f"scale {mode}: median {t:.1f} s wall ({c:.1f} s CPU), peak RSS {m:.0f} MB over {len(rs)} run(s) "
              f"(targets: <= 60 s, <= 4096 MB on a 2-core machine)")


def report_time(ws: Path, repeat: int) -> None:
    """WS/report.html made from scratch vs with its picture sections reused (nothing changed).
    Works on a copy: the workspace given is not written."""
    from pipelines import report

    tmp = Path(f"/tmp/bench_mesh_report_{os.getpid()}")
    shutil.copytree(ws, tmp, ignore=shutil.ignore_patterns("*.pfm", "fused.ply", "mesh.ply"))
    full, reused = [], []
    try:
        for _ in range(max(repeat, 3)):
            (tmp / "report.html").unlink(missing_ok=True)
            t = time.perf_counter()
            report.write(tmp)
            full.append(time.perf_counter() - t)
            t = time.perf_counter()
            report.write(tmp)
            reused.append(time.perf_counter() - t)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print(f"report: made from scratch median {np.median(full):.3f} s, pictures reused median {np.median(reused):.3f} s "
          f"({np.median(full) / np.median(reused):.1f}x) over {len(full)} runs; loadavg {_loadavg()}")


def screenshot(ws: Path, png: Path) -> None:
    from pipelines import report

    page = report.write(ws)
    chrome = shutil.which("chromium") or shutil.which("chromium-browser")
    if chrome is None:
        raise SystemExit("chromium is not installed (apt-get install -y chromium)")
    prof = Path(f"/tmp/bench_mesh_chrome_{os.getpid()}")
    subprocess.run([chrome, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                    "--disable-background-networking", "--disable-component-update", "--disable-sync",
                    f"--user-data-dir={prof}", f"--screenshot={png}", "--window-size=1280,2000", page.as_uri()],
                   capture_output=True, timeout=120)
    shutil.rmtree(prof, ignore_errors=True)
    print(f"screenshot of {page} -> {png}")


def main() -> None:
    if len(sys.argv) == 5 and sys.argv[1] == "--_child":
        return _scale_child(int(sys.argv[2]), sys.argv[3], sys.argv[4])
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", nargs="*", default=[], help="kind:seed, e.g. object:21 street:22 room:23")
    ap.add_argument("--workspaces", nargs="*", default=[],
                    help="WS=SCENE pairs: remesh a workspace's fused.ply (a synth SCENE's chain) and score it")
    ap.add_argument("--variants", nargs="*", default=[], metavar="JSON",
                    help="with --workspaces: also score these mesh options, e.g. '{\"trim_cells\": 2.25}'")
    ap.add_argument("--size", type=int, nargs=2, default=(640, 480))
    ap.add_argument("--views", type=int, default=12)
    ap.add_argument("--root", type=Path, default=Path("/tmp/bench_mesh"), help="scenes and workspaces (reused)")
    ap.add_argument("--points", type=int, default=0, help="scale test: number of points (e.g. 5000000)")
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--modes", nargs="*", default=["default"], choices=sorted(MODES),
                    help="scale test: configurations, alternated per repeat (single-d10 = the earlier method)")
    ap.add_argument("--report", type=Path, default=None, help="time WS/report.html of this workspace (on a copy)")
    ap.add_argument("--screenshot", type=Path, default=None, help="report.html of the first scene in Chromium")
    a = ap.parse_args()
    from pipelines import log

    log.setup(quiet=True)
    rows = []
    jobs = [lambda k=k, s=s: quality(k, int(s), tuple(a.size), a.views, a.root) for k, s in
            (spec.split(":") for spec in a.scenes)]
    variants = [json.loads(v) for v in a.variants]
    jobs += [lambda w=w, s=s: score_workspace(Path(w), Path(s), variants)
             for w, s in (spec.split("=") for spec in a.workspaces)]
    for job in jobs:
        r = job()
        rows.append(r)
        c, m = r["cloud"], r["mesh"]
        print(f"{r['scene']:>10}  cloud: acc {1000 * c['accuracy_median']:.2f} mm, far {100 * c['far_points']:.2f} % "
              f"of points ({_per_area(c, True)}), comp {100 * c['completeness']:.1f} %, {c['points']:,} pts | mesh: "
              f"acc {1000 * m['accuracy_median']:.2f} mm ({_per_area(m, False)}), far "
              f"{100 * m['far_area']:.2f} % of area, comp "
              f"{100 * m['completeness']:.1f} %, {m['triangles']:,} tris, depth {r['depth']}, {r['seconds']:.1f} s, "
              f"{r['peak_rss_mb']:.0f} MB [{_targets(c, m)}]{_sources(m)} | loadavg {_loadavg()}", flush=True)
        for v in r.get("variants", []):
            vm = v["mesh"]
            print(f"{'':>10}  variant {json.dumps(v['options'])}: acc {1000 * vm['accuracy_median']:.2f} mm "
                  f"({_per_area(vm, False)}), far "
                  f"{100 * vm['far_area']:.2f} % of area, comp {100 * vm['completeness']:.1f} %, {vm['triangles']:,} "
                  f"tris, depth {v['depth']}, {v['seconds']:.1f} s [{_targets(c, vm)}]{_sources(vm)}", flush=True)
    if rows:
        ratio = np.median([r["mesh"]["accuracy_median"] / r["cloud"]["accuracy_median"] for r in rows])
        comp = np.median([r["mesh"]["completeness"] - r["cloud"]["completeness"] for r in rows])
        far = max(r["mesh"]["far_area"] for r in rows)
        ratio_a = np.median([r["mesh"]["accuracy_median_area"] / r["cloud"]["accuracy_median_area"] for r in rows])
        print(f"median mesh/cloud accuracy ratio {ratio:.2f} (target <= 1; per area {ratio_a:.2f}), median completeness "
              f"gain {100 * comp:+.1f} points (target >= 0), worst far area {100 * far:.2f} % (target <= 2 %)")
    if a.points:
        scale(a.points, a.repeat, a.modes)
    if a.report:
        report_time(a.report, a.repeat)
    if a.screenshot and rows:
        screenshot(Path(rows[0]["ws"]), a.screenshot)


if __name__ == "__main__":
    main()
