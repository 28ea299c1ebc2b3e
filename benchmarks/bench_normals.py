"""Normals stage benchmark: Omnidata tiled inference cost, tiling-merge accuracy, closed form from depth.

    python benchmarks/bench_normals.py                 # all three parts, 1152x864, CPU
    python benchmarks/bench_normals.py --part merge    # only the (fast) merge accuracy
    python benchmarks/bench_normals.py --device cuda --precision bf16

Omnidata runs with random weights (no checkpoint can be downloaded here): timings and memory are
real, predictions are not. Merge accuracy uses a stand-in predictor that returns the ground-truth
normals of a synthetic scene (pipelines.synth) under a random rotation (up to --max-deg) plus
Gaussian noise per tile, so the error measures the merging alone. Timings on a shared CPU are noisy.
"""

from __future__ import annotations

import argparse
import math
import resource
import time

import numpy as np
import torch


def rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: KiB


def angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.degrees(np.arccos(np.clip((a * b).sum(0), -1, 1)))


def scene(w: int, h: int, kind: str = "room", seed: int = 2):
    from pipelines.synth import make_scene, render_views, sample_cameras

    sc = make_scene(kind, seed, False)
    cams = sample_cameras(sc, 1, (w, h), seed)
    r = render_views(sc, cams, (w, h))
    return r["depth"][0], r["normals"][0], cams[0].K, r["part"][0], r["planar"][0]


def bench_omnidata(w: int, h: int, tile: int, overlap: int, batch: int, device: str, precision: str,
                   runs: int):
    from pipelines.normals.omnidata import build, make_predictor
    from pipelines.normals.tiling import TilingConf, predict_tiled, tile_boxes

    dev = torch.device(device)
    base = rss_mb()
    model = build().eval()
    predict = make_predictor(model, dev, precision)
    img = torch.rand(3, h, w)
    conf = TilingConf(tile, overlap, batch)
    n_tiles = len(tile_boxes(h, w, tile, overlap)) + 1
    if dev.type == "cuda":
        torch.cuda.reset_peak_memory_stats()
    predict(torch.rand(1, 3, tile, tile))  # warm-up
    times, cpu = [], []
    for _ in range(runs):
        t, c = time.perf_counter(), time.process_time()
        out = predict_tiled(img, predict, conf)
        if dev.type == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    assert out.shape == (3, h, w)
    row = {"image": f"{w}x{h}", "tiles(+whole)": n_tiles, "tile/overlap/batch": f"{tile}/{overlap}/{batch}",
           "device": f"{device} {precision}", "threads": torch.get_num_threads(),
           "s/image (median)": float(np.median(times)), "s/tile": float(np.median(times)) / n_tiles,
           # CPU seconds of this process: on a shared machine closer to the idle-machine cost x threads.
           "CPU s/image": float(np.median(cpu)),
           "peak RSS MB": rss_mb(), "RSS above start MB": rss_mb() - base}
    if dev.type == "cuda":
        row["peak GPU MB"] = torch.cuda.max_memory_allocated() / 2**20
    return row


def bench_merge(w: int, h: int, tile: int, overlap: int, max_deg: float, noise: float, seed: int):
    from pipelines.normals.tiling import TileMosaic, TilingConf, predict_tiled, tile_boxes, tile_starts

    _, gt, _, _, _ = scene(w, h)
    image = torch.from_numpy((gt + 1) / 2)
    g = torch.Generator().manual_seed(seed)
    calls = {"n": 0}

    def rot(deg):
        a = torch.randn(3, generator=g)
        a = a / a.norm()
        K = torch.tensor([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
        t = math.radians(deg)
        return torch.eye(3) + math.sin(t) * K + (1 - math.cos(t)) * K @ K

    def standin(tiles):
        n = tiles * 2 - 1
        out = []
        for x in n:
            R = torch.eye(3) if calls["n"] == 0 else rot(max_deg * torch.rand(1, generator=g).item())
            out.append((R @ x.reshape(3, -1)).reshape(x.shape) + noise * torch.randn(x.shape, generator=g))
        calls["n"] += 1
        return torch.stack(out)

    t = time.perf_counter()
    merged = predict_tiled(image, standin, TilingConf(tile, overlap, 8)).numpy()
    secs = time.perf_counter() - t
    err = angle_deg(merged, gt)
    band = np.zeros((h, w), bool)
    for y in tile_starts(h, tile, overlap)[1:]:
        band[max(y - 2, 0):y + 3] = True
    for x in tile_starts(w, tile, overlap)[1:]:
        band[:, max(x - 2, 0):x + 3] = True
    for y in tile_starts(h, tile, overlap)[:-1]:
        band[y + tile - 3:y + tile + 2] = True
    for x in tile_starts(w, tile, overlap)[:-1]:
        band[:, x + tile - 3:x + tile + 2] = True
    # Control: the same kind of tiles blended without any rotation alignment.
    ctrl = TileMosaic(h, w, tile, overlap, min_overlap=10**12)
    calls["n"] = 1
    for y, x in tile_boxes(h, w, tile, overlap):
        ctrl.add(standin(image[None, :, y:y + tile, x:x + tile])[0], y, x)
    cerr = angle_deg(ctrl.result().numpy(), gt)
    return {"image": f"{w}x{h}", "tile/overlap": f"{tile}/{overlap}", "per-tile rot <= deg": max_deg,
            "noise": noise, "median err deg": float(np.median(err)),
            "p90 err deg": float(np.percentile(err, 90)),
            "seam/interior (mean)": float(err[band].mean() / err[~band].mean()),
            "no-align median deg": float(np.median(cerr)), "merge s (excl. model)": secs}


def bench_from_depth(w: int, h: int, kind: str):
    from scipy.ndimage import maximum_filter, minimum_filter

    from pipelines.normals.from_depth import normals_from_depth

    depth, gt, K, part, planar = scene(w, h, kind)
    d, Kt = torch.from_numpy(depth)[None], torch.from_numpy(K).float()[None]
    rows = []
    for jump in (None, 0.05):
        t = time.perf_counter()
        n = normals_from_depth(d, Kt, max_depth_jump=jump)[0].numpy()
        secs = time.perf_counter() - t
        err = angle_deg(n, gt)
        ok = ((maximum_filter(part, 9) == minimum_filter(part, 9))
              & (minimum_filter((depth > 0).astype(np.uint8), 9) > 0))
        rows.append({"scene": f"{kind} {w}x{h}", "max_depth_jump": jump, "s": secs,
                     "planar median deg": float(np.median(err[planar & ok])),
                     "overall median deg (no edges)": float(np.median(err[ok])),
                     "all pixels mean deg": float(err[(depth > 0) & (np.abs(n).sum(0) > 0)].mean())})
    return rows


def table(rows: list[dict]) -> str:
    keys = list(rows[0])
    fmt = [[f"{r[k]:.3f}" if isinstance(r[k], float) else str(r[k]) for k in keys] for r in rows]
    widths = [max(len(k), *(len(f[i]) for f in fmt)) for i, k in enumerate(keys)]
    lines = [" | ".join(k.ljust(wd) for k, wd in zip(keys, widths)), "-+-".join("-" * wd for wd in widths)]
    lines += [" | ".join(v.ljust(wd) for v, wd in zip(f, widths)) for f in fmt]
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--part", choices=["all", "omnidata", "merge", "depth"], default="all")
    p.add_argument("--size", type=int, nargs=2, default=(1152, 864), metavar=("W", "H"))
    p.add_argument("--tile-size", type=int, default=384)
    p.add_argument("--overlap", type=int, default=192)
    p.add_argument("--batch-size", type=int, default=4)
    p.add_argument("--device", default="cpu")
    p.add_argument("--precision", choices=["fp32", "bf16", "fp16"], default="fp32")
    p.add_argument("--runs", type=int, default=1)
    p.add_argument("--max-deg", type=float, default=20.0)
    p.add_argument("--noise", type=float, default=0.03)
    a = p.parse_args()
    w, h = a.size
    if a.part in ("all", "merge"):
        print("\n## tiling merge accuracy (stand-in predictor, synthetic room)\n")
        print(table([bench_merge(w, h, a.tile_size, a.overlap, a.max_deg, a.noise, 0)]))
    if a.part in ("all", "depth"):
        print("\n## normals from GT depth (closed form)\n")
        print(table(bench_from_depth(w, h, "room") + bench_from_depth(w, h, "object")))
    if a.part in ("all", "omnidata"):
        print("\n## Omnidata DPT-Hybrid tiled inference (random weights)\n")
        print(table([bench_omnidata(w, h, a.tile_size, a.overlap, a.batch_size, a.device, a.precision,
                                    a.runs)]))


if __name__ == "__main__":
    main()
