"""benchmarks/bench_mvs.py --methods: a method spec's options parse as JSON, lists (nested too) whole."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

_path = Path(__file__).parents[2] / "benchmarks" / "bench_mvs.py"
_spec = importlib.util.spec_from_file_location("bench_mvs", _path)
bench_mvs = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench_mvs)


@pytest.mark.parametrize("spec, want", [
    ("classic", ("classic", {})),
    ("classic:planar=false,pm_max_cost=0.9", ("classic", {"planar": False, "pm_max_cost": 0.9})),
    ("classic:windows=[5,5,7],passes=2", ("classic", {"windows": [5, 5, 7], "passes": 2})),
    # before: split at the "],[" inside the outer list, and json.loads failed with a traceback
    ("classic:x=[[1,2],[3,4]],y=[[5]],z=1", ("classic", {"x": [[1, 2], [3, 4]], "y": [[5]], "z": 1})),
])
def test_method_spec_keeps_lists_whole(spec, want):
    assert bench_mvs.method_spec(spec) == want


@pytest.mark.parametrize("spec, line", [("classic:x=nope", "x=nope is not NAME=JSON"),
                                        ("classic:x=[1,2", "unbalanced brackets")])
def test_a_bad_spec_is_one_line(spec, line):
    with pytest.raises(SystemExit, match=line):
        bench_mvs.method_spec(spec)
