"""The report's files written the fast way are the files the plain way writes."""

from __future__ import annotations

import errno
import os

import numpy as np
import pytest

from pipelines import io
from pipelines.evaluate import native, report


def _vis(rng, n):
    xyz = rng.normal(0, 3, (n, 4))[:, :3]  # float64, not contiguous: converted once per cloud
    vis = []
    for k, palette in enumerate(([[0, 255, 0], [255, 0, 0]], [[0, 255, 0], [255, 0, 0], [0, 0, 255]])):
        vis.append({"file": f"classes_{k}.ply", "xyz": xyz, "classes": rng.integers(0, len(palette), n).astype(np.uint8),
                    "palette": palette})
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
