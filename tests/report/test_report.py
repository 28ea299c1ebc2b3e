"""WS/report.html: what it shows (every stage with its time, cache state, SfM figures, previews),
that every picture it embeds decodes and every file it links exists, and how it looks in a browser."""

from __future__ import annotations

import base64
import json
import re
import shutil
import subprocess
from html.parser import HTMLParser
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from gomvs_cli.main import cli
from pipelines import report
from pipelines.workspace import STAGE_ORDER, Workspace


class _Links(HTMLParser):
    def __init__(self):
        super().__init__()
        self.imgs, self.hrefs, self.rows = [], [], []
        self._row = None

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "img":
            self.imgs.append(a.get("src", ""))
        if tag == "a" and "href" in a:
            self.hrefs.append(a["href"])
        if tag == "tr":
            self._row = []

    def handle_data(self, data):
        if self._row is not None:
            self._row.append(data)

    def handle_endtag(self, tag):
        if tag == "tr" and self._row is not None:
            self.rows.append(" ".join(self._row))
            self._row = None


def _parse(page: Path) -> _Links:
    p = _Links()
    p.feed(page.read_text())
    return p


def _decode(src: str) -> np.ndarray | None:
    m = re.match(r"data:image/(png|jpeg);base64,(.*)", src, re.S)
    assert m, f"not an embedded image: {src[:60]}"
    return cv2.imdecode(np.frombuffer(base64.b64decode(m.group(2)), np.uint8), cv2.IMREAD_COLOR)


@pytest.fixture()
def ws(mesh_chain, tmp_path):
    ws = tmp_path / "ws"
    shutil.copytree(mesh_chain[1], ws)
    return ws


def test_every_command_refreshes_the_report_and_says_where(ws):
    (ws / "report.html").unlink()
    r = CliRunner().invoke(cli, ["fuse", "-w", str(ws)])
    assert r.exit_code == 0, r.output
    assert str(ws / "report.html") in r.output.replace("\n", "")
    page = (ws / "report.html").read_text()
    assert "gomvs fuse -w" in page and "every stage was a cache hit" in page


def test_report_content_images_and_links(ws, mesh_chain):
    # Scores inside the workspace (gomvs eval refreshes the page too), then a changed mesh option:
    # mesh runs now, the other stages are cache hits.
    r = CliRunner().invoke(cli, ["eval", str(ws), "--gt-depth", str(mesh_chain[0] / "gt" / "depth")])
    assert r.exit_code == 0, r.output
    assert "Evaluation" in (ws / "report.html").read_text()
    r = CliRunner().invoke(cli, ["mesh", "-w", str(ws), "--simplify", "4000"])
    assert r.exit_code == 0, r.output
    page = ws / "report.html"
    links = _parse(page)
    # Every embedded picture decodes; every linked file exists beside the page; nothing from the network.
    assert len(links.imgs) >= 6 * 3 + 3  # 6 views x (image, depth, confidence) + top view + cloud + mesh
    for src in links.imgs:
        img = _decode(src)
        assert img is not None and img.size > 0 and img.std() > 0
    for href in links.hrefs:
        assert not re.match(r"[a-z]+://", href), href
        assert (ws / href).is_file(), href
    text = page.read_text()
    assert "http://" not in text and "https://" not in text
    # Every stage has a row with its cache state and its time from the manifest.
    rows = {r.split()[0]: r for r in links.rows[1:] if r.split()}
    for stage in STAGE_ORDER:
        m = json.loads((ws / stage / "manifest.json").read_text())
        row = rows[stage]
        assert f"{m['seconds']:.1f} s" in row, row
        assert ("ran now" if stage == "mesh" else "cached") in row, row
        assert f"{m['peak_rss_mb']:.0f} MB" in row, row
    assert "gomvs mesh -w" in text and "--simplify 4000" in text
    assert "depth maps vs GT depth" in text and any(h.startswith("eval_depth/") for h in links.hrefs)


def test_sfm_figures_dropped_photos_and_stale_stages(ws):
    # The page reads what SfM recorded: registered/total, the dropped photos by name, the error.
    m = json.loads((ws / "sfm" / "manifest.json").read_text())
    m.update(registered=5, images=7, unregistered=["IMG_0042.jpg", "IMG_0043.jpg"], reprojection_error=0.61,
             points=812)
    (ws / "sfm" / "manifest.json").write_text(json.dumps(m))
    f = json.loads((ws / "fuse" / "manifest.json").read_text())
    f["key"] = "000000000000"  # fusion reran with other options since the mesh was made
    (ws / "fuse" / "manifest.json").write_text(json.dumps(f))
    text = report.build(Workspace(ws))
    assert "5/7" in text and "IMG_0042.jpg, IMG_0043.jpg" in text and "0.61 px" in text
    assert re.search(r"mesh</b></td><td><span class='state stale'>stale</span> \(fuse changed\)", text)


def _chromium() -> str | None:
    return shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.mark.skipif(_chromium() is None,
                    reason="chromium is not installed (.ci/run installs Debian's package)")
def test_report_in_headless_chromium(ws, tmp_path):
    page = report.write(ws)
    shot = tmp_path / "report.png"
    cmd = [_chromium(), "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
           "--disable-background-networking", "--disable-component-update", "--disable-sync",
           f"--user-data-dir={tmp_path / 'profile'}", f"--screenshot={shot}", "--window-size=1280,2000",
           page.as_uri()]
    subprocess.run(cmd, capture_output=True, timeout=120, check=False)
    img = cv2.imread(str(shot))
    assert img is not None and img.shape[:2] == (2000, 1280)
    # A rendered page, not a blank one: the dark header band on top and embedded pictures below.
    assert img[:40].mean() < 90 and img[40:].std() > 20


def test_cached_rerun_reuses_the_pictures_and_a_changed_manifest_remakes_them(ws, monkeypatch):
    """A fully cached command rewrites only the command and stage table (the pictures come from
    the page already written); a command that rewrites a manifest makes the pictures again."""
    from pipelines.report import page as page_mod

    made = []
    embed = page_mod._embed
    monkeypatch.setattr(page_mod, "_embed", lambda *a, **k: made.append(a[0]) or embed(*a, **k))
    report.write(ws)  # the page as the current code writes it
    before = (ws / "report.html").read_text()
    made.clear()
    r = CliRunner().invoke(cli, ["fuse", "-w", str(ws)])  # every stage a cache hit
    assert r.exit_code == 0, r.output
    text = (ws / "report.html").read_text()
    assert made == [] and "gomvs fuse -w" in text and "every stage was a cache hit" in text
    pictures = re.compile(r"<!--pictures \w+-->.*<!--/pictures-->", re.S)
    assert pictures.search(text).group(0) == pictures.search(before).group(0)
    assert len(_parse(ws / "report.html").imgs) >= 6 * 3 + 3

    # a new mesh manifest and preview
    r = CliRunner().invoke(cli, ["mesh", "-w", str(ws), "--simplify", "3000"])
    assert r.exit_code == 0, r.output
    text = (ws / "report.html").read_text()
    assert any(str(p).endswith("mesh/preview.png") for p in made)
    tris = json.loads((ws / "mesh" / "manifest.json").read_text())["stats"]["triangles"]
    assert f"Mesh: {tris:,} triangles" in text
    assert pictures.search(text).group(0) != pictures.search(before).group(0)
