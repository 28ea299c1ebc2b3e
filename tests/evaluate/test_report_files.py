"""The report's files written the fast way are the files the plain way writes."""

from __future__ import annotations

import errno
import importlib.util
import os
from pathlib import Path

import numpy as np
import pytest

from pipelines import io
from pipelines.evaluate import native, report


def _vis(rng, n):
    xyz = rng.normal(0, 3, (n, 4))[:, :3]  # float64, not contiguous: converted once per cloud
    vis = []
    for k, palette in enumerate(([[0, 255, 0], [255, 0, 0]], [[0, 255, 0], [255, 0, 0], [0, 0, 255]])):
        vis.append({"file": f"classes_{k}.ply", "xyz": xyz,
                    "classes": rng.integers(0, len(palette), n).astype(np.uint8), "palette": palette})
    rgb = rng.uniform(-40, 300, (n, 3))  # clipped to 0..255, then cut to uint8 as numpy casts
    vis.append({"file": "rgb.ply", "xyz": xyz[::-1], "rgb": rgb})
    return vis


@pytest.mark.parametrize("n", [0, 1, 65535, 65537, 140_001])  # around the C writer's 65536-point chunks
def test_coloured_clouds_from_c_equal_the_numpy_records(tmp_path, monkeypatch, n):
    rng = np.random.default_rng(n)
    vis = _vis(rng, n)
    files = {}
    for flag in ("1", "0"):
        monkeypatch.setenv("GOMVS_NATIVE", flag)
        native.reset()
        assert (native.lib() is not None) == (flag == "1")
        res = {"vis": list(vis)}
        report.write_vis(res, tmp_path / flag)
        assert res["files"] == [v["file"] for v in vis] and "vis" not in res
        files[flag] = {f: (tmp_path / flag / f).read_bytes() for f in res["files"]}
    native.reset()
    assert files["1"] == files["0"]
    for v in vis:  # and they hold what was asked
        ply = io.read_ply(tmp_path / "1" / v["file"])
        np.testing.assert_array_equal(ply["xyz"], np.float32(v["xyz"]))
        want = (np.asarray(v["palette"])[v["classes"]] if "classes" in v
                else np.clip(v["rgb"], 0, 255).astype(np.uint8))
        np.testing.assert_array_equal(ply["rgb"], want)
    assert not list((tmp_path / "1").glob(".*"))  # no temp file left


def test_c_writer_reports_a_full_disk_and_a_bad_class():
    if native.lib() is None:
        pytest.skip("no C compiler")
    xyz = np.zeros((70_000, 3), np.float32)
    fd = os.open("/dev/full", os.O_WRONLY)
    try:
        with pytest.raises(OSError) as e:
            native.write_vertices(fd, xyz, rgb=np.zeros((70_000, 3), np.uint8))
        assert e.value.errno == errno.ENOSPC
    finally:
        os.close(fd)
    fd = os.open(os.devnull, os.O_WRONLY)
    try:
        bad = np.zeros(70_000, np.uint8)
        bad[-1] = 2
        with pytest.raises(OSError) as e:
            native.write_vertices(fd, xyz, classes=bad, palette=np.zeros((2, 3), np.uint8))
        assert e.value.errno == errno.EINVAL
    finally:
        os.close(fd)


SPEC = {"title": "scores vs tolerance", "xlabel": "tolerance (m)", "ylabel": "score", "logx": True,
        "x": [0.01, 0.02, 0.05, 0.1],
        "series": {"F1": np.float32([0.2, 0.5, 0.8, 0.9]), "acc": [0.1, 0.4, 0.7, 1.0]},
        "vlines": [{"x": 0.02, "label": "tau"}]}
CURVE = {"title": "cumulative", "xlabel": "d", "ylabel": "fraction", "x": np.geomspace(0.001, 1, 40),
         "series": {"a": np.linspace(0, 1, 40) ** 2}}


def _shadow_matplotlib(tmp_path, monkeypatch, body: str) -> None:
    """The helper (not this process) finds a matplotlib that runs ``body`` on import."""
    pkg = tmp_path / "shadow" / "matplotlib"
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text(body)
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(pkg.parent), os.environ.get("PYTHONPATH", "")]))


def test_plots_from_the_helper_process_equal_plots_drawn_here(tmp_path):
    pytest.importorskip("matplotlib")
    from pipelines.evaluate import plots

    p = plots.Plotter()
    # its own session: a Ctrl-C at the terminal does not reach it
    assert os.getsid(p.proc.pid) != os.getsid(0)
    (tmp_path / "here").mkdir()
    p.send([(SPEC, tmp_path / "f1.png"), (CURVE, tmp_path / "cum.png")])
    assert p.results(None) == [True, True]  # None: nothing may be drawn here
    assert p.proc is None
    assert plots.draw(SPEC, tmp_path / "here" / "f1.png") and plots.draw(CURVE, tmp_path / "here" / "cum.png")
    for f in ("f1.png", "cum.png"):
        assert (tmp_path / f).read_bytes() == (tmp_path / "here" / f).read_bytes()
    assert sorted(x.name for x in tmp_path.iterdir()) == ["cum.png", "f1.png", "here"]  # no temp files


def test_a_helper_that_dies_leaves_the_plots_to_this_process(tmp_path, monkeypatch):
    _shadow_matplotlib(tmp_path, monkeypatch, "import os\nos._exit(3)\n")
    from pipelines.evaluate import plots

    here = []
    p = plots.Plotter()
    p.send([(SPEC, tmp_path / "f1.png"), (CURVE, tmp_path / "cum.png")])
    assert p.results(lambda spec, path: here.append(Path(path).name) or True) == [True, True]
    assert here == ["f1.png", "cum.png"]


def test_helper_without_matplotlib_and_a_failed_write(tmp_path, monkeypatch, caplog):
    from pipelines.evaluate import plots

    p = plots.Plotter()  # the real matplotlib (if any): the folder is missing, the write fails
    p.send([(SPEC, tmp_path / "missing" / "f1.png")])
    if importlib.util.find_spec("matplotlib"):
        with pytest.raises(OSError) as e:
            p.results(None)
        assert e.value.errno == errno.ENOENT and "missing" in str(e.value.filename)
    _shadow_matplotlib(tmp_path, monkeypatch, "raise ImportError('no matplotlib here')\n")
    res = {"name": "ws", "source": "ws/depth", "seconds": 0.1, "scores": {},
           "plots": [dict(SPEC, file="f1.png")]}
    p = plots.Plotter()
    rep = report.write([res], tmp_path / "rep", "gt_depth", plotter=p)
    assert rep["results"][0]["files"] == [] and not (tmp_path / "rep" / "f1.png").exists()
    assert (tmp_path / "rep" / "report.json").exists()
    assert "matplotlib is not installed" in caplog.text


def test_an_unused_helper_is_stopped():
    from pipelines.evaluate import plots

    p = plots.Plotter()
    proc = p.proc
    p.close()
    assert proc.poll() is not None and p.proc is None
    p.close()  # twice is fine
