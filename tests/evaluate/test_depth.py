"""`gomvs eval WS --gt-depth DIR`: depth-map metrics against GT depth."""

from __future__ import annotations

import json

import numpy as np
from click.testing import CliRunner

from gomvs_cli.main import cli
from pipelines import io


def _scene(tmp_path):
    rng = np.random.default_rng(0)
    ws, gt = tmp_path / "ws", tmp_path / "scene" / "gt" / "depth"
    (ws / "depth").mkdir(parents=True)
    gt.mkdir(parents=True)
    est_all, gt_all = [], []
    for v in range(3):
        # GT at 2x the estimate's size
        g = np.linspace(2.0, 4.0, 32 * 40).reshape(32, 40).astype(np.float32) + v
        g[:3] = 0  # no GT there
        io.write_pfm(gt / f"{io.view_name(v)}.pfm", np.kron(g, np.ones((2, 2), np.float32)))
        d = g * (1 + rng.normal(0, 0.02, g.shape)).astype(np.float32)
        d[5:8] = 0  # no estimate there
        io.write_pfm(ws / "depth" / f"{io.view_name(v)}.pfm", d)
        est_all.append(d)
        gt_all.append(g)
    return ws, gt, np.stack(est_all).astype(np.float64), np.stack(gt_all).astype(np.float64)


def test_depth_metrics_match_direct_computation(tmp_path):
    ws, gt, d, g = _scene(tmp_path)
    r = CliRunner().invoke(cli, ["-q", "eval", str(ws), "--gt-depth", str(gt), "--depth-abs", "0.05,0.1"])
    assert r.exit_code == 0, r.output
    rep = json.loads((ws / "eval_depth" / "report.json").read_text())["results"][0]
    s = rep["scores"]
    ok = (g > 0) & (d > 0)
    a = np.abs(d - g)[ok]
    rel = a / g[ok]
    assert s["views"] == 3 and s["pixels"] == ok.sum()
    assert abs(s["coverage"] - ok.sum() / (g > 0).sum()) < 1e-12
    np.testing.assert_allclose([s["abs_mean"], s["abs_median"], s["rel_mean"], s["rmse"]],
                               [a.mean(), np.median(a), rel.mean(), np.sqrt((a**2).mean())], rtol=1e-9)
    assert abs(s["rel_within_0.02"] - (rel < 0.02).mean()) < 1e-12
    assert abs(s["within_0.1"] - (a < 0.1).mean()) < 1e-12
    assert 0.5 < s["rel_within_0.02"] < 0.8  # 2 % noise: about 68 % within 2 %
    assert len(rep["per_view"]) == 3 and "depth_rel_cumulative.png" in rep["files"]


def test_missing_gt_names_the_expected_file(tmp_path):
    ws, gt, _, _ = _scene(tmp_path)
    for p in gt.glob("*.pfm"):
        p.unlink()
    r = CliRunner().invoke(cli, ["eval", str(ws), "--gt-depth", str(gt)])
    assert r.exit_code == 1 and "00000000.pfm" in r.output and len(r.output.strip().splitlines()) == 1
