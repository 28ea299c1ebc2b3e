"""The terminal table of `gomvs eval`: every value printed in full at 80 columns (issue 14.4)."""

from __future__ import annotations

from io import StringIO

import pytest
from rich.console import Console

from pipelines.evaluate import report


def _dtu(n, points=12345678, in_mask=9876543):
    res = [{"name": f"scan{s:03d}",
            "scores": {"accuracy": 0.31415926 + s, "completeness": 0.27182818, "overall": 1.2345678,
                       "accuracy_median": 0.1234567, "completeness_median": 0.2345678,
                       "n_reduced": points, "n_in_mask": in_mask}} for s in range(1, n + 1)]
    return {"benchmark": "dtu", "results": res,
            "mean": {"accuracy": 2.5, "completeness": 0.27, "overall": 1.23}}


def _eth3d():
    tols = [0.01, 0.02, 0.05, 0.1, 0.2, 0.5]
    return {"benchmark": "eth3d",
            "results": [{"name": "a_rather_long_scene_name_from_the_benchmark_download", "scores": {
                "tolerances": tols, "accuracy": [0.3141592] * 6, "completeness": [0.9876543] * 6,
                "f1": [0.4780123] * 6}}]}


def _depth():
    scores = {"views": 49, "coverage": 0.912345, "abs_mean": 0.00123456, "abs_median": 0.000987654,
              "rel_mean": 0.0123456,
              "rmse": 0.00345678, **{f"rel_within_{t}": 0.5 + t for t in (0.01, 0.02, 0.05, 0.1)},
              **{f"within_{t}": 0.4 + t for t in (0.001, 0.002)}}
    return {"benchmark": "gt_depth", "results": [{"name": "ws_with_a_long_name", "scores": scores}]}


def _tnt():
    return {"benchmark": "tnt", "results": [{"name": "Courthouse", "scores": {
        "tau": 0.025, "precision": 0.314159, "recall": 0.271828, "fscore": 0.291466, "n_source": 12345678,
        "n_target": 23456789}}]}


def _print(rep, width):
    console = Console(width=width, file=StringIO(), color_system=None)
    report.print_table(rep, console)
    return console.file.getvalue()


# dtu1_81: one row 81 columns wide with its edge space (the bench's scan: 6-digit counts), which
# rich squeezed to 80 by cutting the last heading to "in ma…"
@pytest.mark.parametrize("rep",
                         [_dtu(1), _dtu(1, 284677, 201590), _dtu(3), _dtu(12), _eth3d(), _depth(), _tnt()],
                         ids=["dtu1", "dtu1_81", "dtu3", "dtu12", "eth3d", "depth", "tnt"])
def test_every_value_in_full_at_80_columns(rep):
    out = _print(rep, 80)
    lines = out.splitlines()
    assert max(len(line.rstrip()) for line in lines) <= 80
    assert "…" not in out and "..." not in out
    heads, body = report.rows(rep)
    for row in body:
        for value in row:  # each value whole on one line
            assert any(value in line for line in lines), (value, out)
    for h in heads:
        assert h in out


def test_wide_terminal_keeps_one_row_per_result():
    rep = _dtu(3)
    lines = _print(rep, 200).splitlines()
    heads, body = report.rows(rep)
    assert any(all(h in line for h in heads) for line in lines)  # the header on one line
    for row in body:
        assert any(all(v in line for v in row if v != "-") for line in lines)
