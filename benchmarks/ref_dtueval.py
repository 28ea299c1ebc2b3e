"""DTUeval-python's `eval.py --mode pcd`, restated step by step for benchmarks/bench_eval.py as the speed
reference for `gomvs eval --dtu` (shared/reference/evaluation.md 1.2; the program itself is not
installed here). Same libraries and the same work as the original: open3d to read, a random
shuffle, sklearn's NearestNeighbors(radius=0.2, kd_tree, n_jobs=-1) radius_neighbors plus the
per-point Python loop for the 0.2 mm thinning, the BB+patch window and np.around mask test, k=1
kneighbors both ways, the two coloured visualisation PLYs. One change: the shuffle is seeded
(--seed), so that the kept points, and so the scores, can be compared with gomvs's seeded order.

    python benchmarks/ref_dtueval.py --data CLOUD.ply --scan 1 --dataset_dir GT --vis_out_dir OUT [--seed 0]

Prints `mean_d2s mean_s2d overall` (as the original) and one line of step times on stderr.
Needs scikit-learn (a benchmark-only dependency: pip install scikit-learn==1.9.1).
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np
import open3d as o3d
import sklearn.neighbors as skln
from scipy.io import loadmat


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", required=True)
    ap.add_argument("--scan", type=int, required=True)
    ap.add_argument("--dataset_dir", required=True)
    ap.add_argument("--vis_out_dir", required=True)
    ap.add_argument("--downsample_density", type=float, default=0.2)
    ap.add_argument("--patch_size", type=float, default=60)
    ap.add_argument("--max_dist", type=float, default=20)
    ap.add_argument("--visualize_threshold", type=float, default=10)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    steps = {}
    t = time.perf_counter()

    def step(name):
        nonlocal t
        now = time.perf_counter()
        steps[name] = now - t
        t = now

    data = np.asarray(o3d.io.read_point_cloud(args.data).points)
    data = data[np.random.default_rng(args.seed).permutation(len(data))]  # the original: unseeded shuffle
    step("read+shuffle")
    thresh = args.downsample_density
    nn_engine = skln.NearestNeighbors(n_neighbors=1, radius=thresh, algorithm="kd_tree", n_jobs=-1)
    nn_engine.fit(data)
    rnn_idxs = nn_engine.radius_neighbors(data, radius=thresh, return_distance=False)
    step("radius_neighbors")
    mask = np.ones(len(data), dtype=bool)
    for curr, idxs in enumerate(rnn_idxs):  # the greedy rule, one point at a time
        if mask[curr]:
            mask[idxs] = 0
            mask[curr] = 1
    data_down = data[mask]
    step("greedy loop")

    obs = loadmat(f"{args.dataset_dir}/ObsMask/ObsMask{args.scan}_10.mat")
    obs_mask, bb, res = obs["ObsMask"], obs["BB"].astype(np.float32), obs["Res"]
    patch = args.patch_size
    inbound = ((data_down >= bb[:1] - patch) & (data_down < bb[1:] + patch * 2)).sum(axis=-1) == 3
    data_in = data_down[inbound]
    data_grid = np.around((data_in - bb[:1]) / res).astype(np.int32)
    grid_inbound = ((data_grid >= 0) & (data_grid < np.expand_dims(obs_mask.shape, 0))).sum(axis=-1) == 3
    data_grid_in = data_grid[grid_inbound]
    in_obs = obs_mask[data_grid_in[:, 0], data_grid_in[:, 1], data_grid_in[:, 2]].astype(bool)
    data_in_obs = data_in[grid_inbound][in_obs]
    step("mask")

    stl = np.asarray(
        o3d.io.read_point_cloud(f"{args.dataset_dir}/Points/stl/stl{args.scan:03}_total.ply").points)
    nn_engine.fit(stl)
    dist_d2s, _ = nn_engine.kneighbors(data_in_obs, n_neighbors=1, return_distance=True)
    mean_d2s = dist_d2s[dist_d2s < args.max_dist].mean()
    step("d2s")

    plane = loadmat(f"{args.dataset_dir}/ObsMask/Plane{args.scan}.mat")["P"]
    stl_hom = np.concatenate([stl, np.ones_like(stl[:, :1])], -1)
    above = (plane.reshape((1, 4)) * stl_hom).sum(-1) > 0
    stl_above = stl[above]
    nn_engine.fit(data_in)
    dist_s2d, _ = nn_engine.kneighbors(stl_above, n_neighbors=1, return_distance=True)
    mean_s2d = dist_s2d[dist_s2d < args.max_dist].mean()
    step("s2d")

    # visualisation: red-white by error, blue outside the mask / below the plane, green beyond max_dist
    vis_dist = args.visualize_threshold
    red, white = np.array([[1, 0, 0]], np.float64), np.array([[1, 1, 1]], np.float64)
    data_color = np.tile(np.array([[0.0, 0, 1]]), (len(data_down), 1))
    data_alpha = dist_d2s.clip(max=vis_dist) / vis_dist
    idx_obs = np.where(inbound)[0][grid_inbound][in_obs]
    data_color[idx_obs] = red * data_alpha + white * (1 - data_alpha)
    data_color[idx_obs[dist_d2s[:, 0] >= args.max_dist]] = [0, 1, 0]
    stl_color = np.tile(np.array([[0.0, 0, 1]]), (len(stl), 1))
    stl_alpha = dist_s2d.clip(max=vis_dist) / vis_dist
    stl_color[np.where(above)[0]] = red * stl_alpha + white * (1 - stl_alpha)
    stl_color[np.where(above)[0][dist_s2d[:, 0] >= args.max_dist]] = [0, 1, 0]
    for name, pts, col in (("d2s", data_down, data_color), ("s2d", stl, stl_color)):
        pcd = o3d.geometry.PointCloud()
        pcd.points = o3d.utility.Vector3dVector(pts)
        pcd.colors = o3d.utility.Vector3dVector(col)
        o3d.io.write_point_cloud(f"{args.vis_out_dir}/vis_{args.scan:03}_{name}.ply", pcd)
    step("visualisation")

    print(mean_d2s, mean_s2d, (mean_d2s + mean_s2d) / 2)
    print("step wall seconds: " + ", ".join(f"{k} {v:.2f}" for k, v in steps.items()), file=sys.stderr)


if __name__ == "__main__":
    main()
