"""`gomvs eval` when its report cannot be written, and on a cloud with no points (issue #13, case 10)."""

from __future__ import annotations

import errno

import numpy as np
import pytest
from click.testing import CliRunner

from gomvs_cli.main import cli
from pipelines import io


@pytest.fixture(scope="module")
def eth3d(tmp_path_factory):
    root = tmp_path_factory.mktemp("eth3d_faults")
    ev = root / "scene" / "dslr_scan_eval"
    ev.mkdir(parents=True)
    g = np.arange(-0.2, 0.2, 0.01) + 0.0013
    y, z = np.meshgrid(g, g)
    wall = np.c_[np.full(y.size, 2.0), y.ravel(), z.ravel()]
    io.write_ply(ev / "scan1.ply", wall)
    (ev / "scan_alignment.mlp").write_text(
        '<MeshLabProject><MeshGroup><MLMesh label="scan1.ply" filename="scan1.ply"><MLMatrix44>'
        "1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1</MLMatrix44></MLMesh></MeshGroup></MeshLabProject>")
    io.write_ply(root / "rec.ply", wall + 0.001)
    return root


def test_unwritable_report_folder_prints_the_scores_first(eth3d):
    blocker = eth3d / "a_file"
    blocker.write_text("")
    r = CliRunner().invoke(cli, ["eval", str(eth3d / "rec.ply"), "--eth3d", str(eth3d / "scene"),
                                 "-o", str(blocker / "report"), "--no-plots"])
    assert r.exit_code == 1, r.output
    table, error = r.output.index("accuracy"), r.output.index("error: ")
    assert table < error, r.output  # the computed table comes before the error
    last = r.output.strip().splitlines()[-1]
    assert last.startswith("error: ") and "-o DIR" in last and "not saved" in last, last
    assert "Traceback" not in r.output and "internal error" not in r.output


def test_full_disk_while_writing_the_report(eth3d, monkeypatch):
    from pipelines.evaluate import report

    def full(path, data):
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr(report.io, "atomic_write_bytes", full)
    r = CliRunner().invoke(cli, ["eval", str(eth3d / "rec.ply"), "--eth3d", str(eth3d / "scene"),
                                 "-o", str(eth3d / "rep_full"), "--no-plots", "--no-clouds"])
    assert r.exit_code == 1, r.output
    assert "accuracy" in r.output
    last = r.output.strip().splitlines()[-1]
    assert "report.json" in last and "No space left" in last, last


@pytest.mark.parametrize("xyz", [np.zeros((0, 3)), np.full((3, 3), np.nan)])
def test_cloud_without_points_is_an_error(eth3d, xyz):
    io.write_ply(eth3d / "empty.ply", xyz)
    r = CliRunner().invoke(cli, ["eval", str(eth3d / "empty.ply"), "--eth3d", str(eth3d / "scene"),
                                 "-o", str(eth3d / "rep_empty"), "--no-plots"])
    assert r.exit_code == 1, r.output
    assert "no points" in r.output and "empty.ply" in r.output, r.output
    assert not (eth3d / "rep_empty" / "report.json").exists()


def test_full_disk_while_writing_the_coloured_clouds(eth3d, monkeypatch):
    """The clouds are written on a second thread while the plots draw: its error still ends the
    command with one line, after the table, and no report.json claims files that are not there."""
    from pipelines.evaluate import report

    real = report.io.atomic_save

    def full(path, writer):
        if str(path).endswith(".ply"):
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        real(path, writer)

    monkeypatch.setattr(report.io, "atomic_save", full)
    out = eth3d / "rep_clouds"
    r = CliRunner().invoke(cli,
                           ["eval", str(eth3d / "rec.ply"), "--eth3d", str(eth3d / "scene"), "-o", str(out)])
    assert r.exit_code == 1, r.output
    assert r.output.index("accuracy") < r.output.index("error: ")
    last = r.output.strip().splitlines()[-1]
    assert ".ply" in last and "No space left" in last and "Traceback" not in r.output, last
    assert not (out / "report.json").exists()
