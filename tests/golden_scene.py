"""The golden vector (shared/reference/golden) as a scene a user would hand to `gomvs import`, and the
release's test loader (general_eval, reference/gomvs.md 3.2) restated to read it back.

Used by the conformance test (tests/depth/test_stage.py) and benchmarks/bench_conformance.py: if the
restated loader gives exactly the golden inputs, then the golden in-process run is what the official
model computes from this scene, and the CLI must equal it bit for bit.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipelines.io import write_image


def _row(values) -> str:
    # float32 values as decimal text that reads back to the same float32 (a float64 repr is exact).
    return " ".join(repr(float(v)) for v in values)


def write_scene(root: Path, inp) -> Path:
    """images/XXXXXXXX.png, cams/XXXXXXXX_cam.txt (stage-3 K, line 11 'depth_min depth_interval' whose
    float32 arange is the golden list) and pair.txt (every other view as a source). Returns root."""
    root = Path(root)
    (root / "cams").mkdir(parents=True, exist_ok=True)
    dv = inp["depth_values"]
    dmin, dint = float(dv[0]), float(dv[1]) - float(dv[0])
    n = inp["imgs"].shape[0]
    for v in range(n):
        rgb = np.round(inp["imgs"][v].transpose(1, 2, 0) * 255).astype(np.uint8)
        write_image(root / "images" / f"{v:08d}.png", rgb)
        p = inp["proj_stage3"][v]
        text = ["extrinsic", *(_row(r) for r in p[0]), "", "intrinsic", *(_row(r) for r in p[1, :3, :3]), "",
                f"{dmin!r} {dint!r}", ""]
        (root / "cams" / f"{v:08d}_cam.txt").write_text("\n".join(text))
    lines = [str(n)]
    for v in range(n):
        srcs = [u for u in range(n) if u != v]
        lines += [str(v), " ".join([str(len(srcs))] + [f"{u} {100.0 - u:.1f}" for u in srcs])]
    (root / "pair.txt").write_text("\n".join(lines) + "\n")
    return root


def write_normal_npy(path: Path, normal: np.ndarray) -> None:
    """(n + 1) / 2 in float64: exact, so the release's decode (npy - 0.5) * 2 gives n back bit for bit."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.save(path, (normal.astype(np.float64) + 1.0) / 2.0)


def official_cam(path: Path, interval_scale: float = 1.0, ndepths: int = 192):
    """general_eval.read_cam_file + the hypothesis list of __getitem__, restated."""
    lines = [ln.rstrip() for ln in Path(path).read_text().splitlines()]
    extrinsic = np.fromstring(" ".join(lines[1:5]), dtype=np.float32, sep=" ").reshape(4, 4)
    intrinsic = np.fromstring(" ".join(lines[7:10]), dtype=np.float32, sep=" ").reshape(3, 3)
    words = lines[11].split()
    dmin, dint = float(words[0]), float(words[1])
    if len(words) >= 3:
        dmax = dmin + int(float(words[2])) * dint
        dint = (dmax - dmin) / ndepths
    dint *= interval_scale
    dv = np.arange(dmin, dint * (ndepths - 0.5) + dmin, dint, dtype=np.float32)
    return extrinsic, intrinsic, dv


def official_inputs(scene: Path, normal_path: Path, views: list[int]) -> dict:
    """The tensors the release's loader feeds the model for reference views[0] (as numpy)."""
    from pipelines.io import read_image

    exts, Ks, imgs = [], [], []
    for v in views:
        e, k, dv_v = official_cam(Path(scene) / "cams" / f"{v:08d}_cam.txt")
        if v == views[0]:
            dv = dv_v
        exts.append(e)
        Ks.append(k)
        imgs.append(read_image(Path(scene) / "images" / f"{v:08d}.png").astype(np.float32).transpose(2, 0, 1) / 255.0)
    normal = ((np.load(normal_path) - 0.5) * 2).astype(np.float32)
    return {"imgs": np.stack(imgs), "extrinsics": np.stack(exts), "intrinsics": np.stack(Ks), "depth_values": dv,
            "normal": normal}
