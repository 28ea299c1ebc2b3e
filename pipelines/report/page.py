"""WS/report.html: one static page about a run, images embedded as data URIs (no network).

Sections: the command, the stages (state, time, peak memory), SfM (registered photos, the dropped
ones, reprojection error, a top view), per-view previews (image, depth, confidence, normals), the
fused cloud and the mesh, and `gomvs eval` scores and plots when they exist. Every figure links to
the full-size file beside the page.
"""

from __future__ import annotations

import base64
import hashlib
import html
import json
import re
import shlex
from pathlib import Path

import cv2

from ..io import atomic_write_bytes, read_cam
from ..workspace import Workspace
from . import collect
from .topview import top_view

VERSION = 2  # of the page's layout: a page written by another version is made again
MAX_VIEWS = 24  # previews shown per kind; the rest are listed by name (all are beside the page)
THUMB = 224  # thumbnail width, px

CSS = """
body{font:15px/1.45 system-ui,-apple-system,'Segoe UI',Roboto,sans-serif;margin:0;\
background:#f4f5f7;color:#1d232b}
header{background:#1d2a3a;color:#fff;padding:22px 32px}header h1{margin:0 0 4px;font-size:24px}
header .sub{color:#b8c4d4;font-size:13px}main{max-width:1220px;margin:0 auto;padding:8px 24px 40px}
section{background:#fff;border-radius:10px;box-shadow:0 1px 3px #0002;margin:18px 0;padding:16px 22px}
h2{font-size:18px;margin:4px 0 12px;color:#24405e}code,pre{font:13px ui-monospace,Menlo,Consolas,monospace}
pre{background:#f0f2f5;padding:10px 12px;border-radius:6px;white-space:pre-wrap;word-break:break-all;\
margin:6px 0}
table{border-collapse:collapse;width:100%;font-size:14px}\
th,td{padding:6px 10px;border-bottom:1px solid #e3e6ea;
text-align:right}th{background:#f0f2f5;font-weight:600}td:first-child,th:first-child{text-align:left}
.state{display:inline-block;padding:1px 9px;border-radius:10px;font-size:12px;font-weight:600}
.ran{background:#d8f3dc;color:#1b5e20}.cached{background:#e3ecfa;color:#1a4b8c}\
.stale{background:#fff1c2;color:#7a5600}
.notrun{background:#eee;color:#777}.cards{display:flex;gap:14px;flex-wrap:wrap;margin:4px 0}
.card{flex:1;min-width:150px;background:#f7f9fb;border:1px solid #e3e6ea;border-radius:8px;padding:10px 14px}
.card b{display:block;font-size:22px;color:#24405e}.card span{font-size:12px;color:#667}
.grid{display:grid;grid-template-columns:repeat(4,1fr);gap:8px}.grid figure{margin:0}
.grid img,.wide img{width:100%;border-radius:4px;display:block;background:#222}
figcaption{font-size:12px;color:#667;margin:2px 0 6px}.wide{margin:8px 0}.two{display:grid;
grid-template-columns:1fr 1fr;gap:18px;align-items:start}.muted{color:#778;font-size:13px}.warn{color:#8a4b00}
.stages td:nth-child(2){text-align:left}\
.vhead{grid-column:1/-1;font-weight:600;font-size:13px;margin-top:6px;color:#445}
"""


def _data_uri(data: bytes, mime: str) -> str:
    return f"data:{mime};base64,{base64.b64encode(data).decode()}"


def _embed(path: Path, width: int | None = None, quality: int = 88) -> str | None:
    """A file's image as a JPEG data URI, resized to ``width`` (None: as is); None if unreadable."""
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        return None
    if width and img.shape[1] > width:
        img = cv2.resize(img, (width, max(1, round(img.shape[0] * width / img.shape[1]))),
                         interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])
    return _data_uri(buf.tobytes(), "image/jpeg") if ok else None


def _figure(ws: Workspace, rel: str, caption: str, width: int | None = None, cls: str = "") -> str:
    uri = _embed(ws.path(rel), width)
    if uri is None:
        return (f'<figure class="{cls}"><figcaption class="warn">{html.escape(rel)}: unreadable'
                '</figcaption></figure>')
    return (f'<figure class="{cls}"><a href="{html.escape(rel)}"><img src="{uri}" '
            f'alt="{html.escape(caption)}"></a>'
            f"<figcaption>{html.escape(caption)}</figcaption></figure>")


def _fmt_s(s) -> str:
    if s is None:
        return "–"
    return f"{s:.1f} s" if s < 120 else f"{s / 60:.1f} min"


def _fmt_mb(mb) -> str:
    if mb is None:
        return "–"
    return f"{mb:.0f} MB" if mb < 1024 else f"{mb / 1024:.2f} GB"


def _stage_outputs(row: dict) -> str:
    m = row.get("manifest") or {}
    s = m.get("stats") or {}
    st = row["stage"]
    if st == "sfm":
        if "registered" in m:
            return (f"{m['registered']}/{m.get('images', '?')} photos registered, "
                    f"{m.get('points', '?')} points")
        return f"{m.get('views', '?')} views imported ({(m.get('options') or {}).get('layout', '')})"
    if st == "normals":
        n = len(m.get("maps") or [])
        return (f"{n} normal maps ({m.get('source', '?')})" if n
                else f"none saved: from the {m.get('source', '?')} depth")
    if st == "depth":
        return (f"{len(m.get('views') or [])} depth maps "
                f"({m.get('method', m.get('options', {}).get('method', ''))})")
    if st == "fuse":
        return f"{s.get('points', 0):,} points from {s.get('views', '?')} views"
    if st == "mesh":
        return f"{s.get('triangles', 0):,} triangles, octree depth {s.get('depth', '?')}"
    return ""


def _stage_table(rows: list[dict]) -> str:
    body = []
    for r in rows:
        cls = r["state"].replace(" ", "")
        why = f" ({', '.join(r['stale_because'])} changed)" if r.get("stale_because") else ""
        label = {"ran": "ran now", "cached": "cached", "stale": "stale", "not run": "not run"}[r["state"]]
        body.append(f"<tr><td><b>{r['stage']}</b></td><td><span class='state {cls}'>{label}</span>{why}</td>"
                    f"<td>{_fmt_s(r.get('seconds'))}</td><td>{_fmt_mb(r.get('peak_rss_mb'))}</td>"
                    "<td style='text-align:left'>"
                    f"{html.escape(_stage_outputs(r)) if r['state'] != 'not run' else ''}</td>"
                    f"<td><code>{r.get('key') or ''}</code></td>"
                    f"<td>{html.escape(r.get('created') or '')}</td></tr>")
    head = ("<tr><th>stage</th><th style='text-align:left'>cache</th><th>time</th><th>peak memory</th>"
            "<th style='text-align:left'>result</th><th>key</th><th>written</th></tr>")
    return f"<table class='stages'>{head}{''.join(body)}</table>"


def _options_block(rows: list[dict]) -> str:
    parts = []
    for r in rows:
        if r["state"] == "not run":
            continue
        opts = json.dumps(r.get("options", {}), sort_keys=True, default=str)
        parts.append(f"<details><summary><b>{r['stage']}</b> "
                     f"options</summary><pre>{html.escape(opts)}</pre></details>")
    return "".join(parts)


def _sfm_section(ws: Workspace, rows: list[dict]) -> str:
    m = next((r.get("manifest") for r in rows if r["stage"] == "sfm"), None)
    if not m:
        return ""
    cards = []
    if "registered" in m:
        cards += [(f"{m['registered']}/{m.get('images', '?')}", "photos registered"),
                  (f"{m.get('reprojection_error', float('nan')):.2f} px", "mean reprojection error"),
                  (f"{m.get('points', '?')}", "sparse points")]
    cards.append((str(m.get("views", "?")), "views for depth"))
    dropped = m.get("unregistered") or []
    parts = ["<div class='cards'>"
             + "".join(f"<div class='card'><b>{html.escape(str(v))}</b><span>{k}</span></div>"
                       for v, k in cards)
             + "</div>"]
    if "registered" not in m:
        parts.append("<p class='muted'>Cameras imported "
                     f"({html.escape(str(m.get('options', {}).get('layout', '')))}"
                     "); no SfM ran, so no sparse points.</p>")
    elif dropped:
        parts.append(f"<p class='warn'>Not registered ({len(dropped)}): "
                     f"{html.escape(', '.join(dropped))}</p>")
    else:
        parts.append("<p class='muted'>Every photo was registered.</p>")
    try:
        ids = [v["id"] for v in collect.views(ws)]
        cams = [read_cam(ws.cam_path(i)) for i in ids]
    except Exception:  # a broken cam file: the stage commands report it; the page goes without the view
        cams = []
    if cams:
        sparse = collect.sparse_points(ws)
        png = top_view(cams, ids, *(sparse or (None, None)))
        what = "cameras (red, tick = viewing direction) and sparse points" if sparse else "cameras"
        parts.append(f"<figure class='wide' style='max-width:620px'><img src='{_data_uri(png, 'image/png')}' "
                     f"alt='top view'><figcaption>Top view of the {what}, looking down the cameras' mean "
                     "up axis.</figcaption></figure>")
    return "<section><h2>Cameras (SfM)</h2>" + "".join(parts) + "</section>"


def _views_section(ws: Workspace) -> str:
    vs = collect.views(ws)
    if not vs:
        return ""
    shown = vs[:MAX_VIEWS]
    cells = []
    for v in shown:
        cells.append(f"<div class='vhead'>view {v['id']} ({v['name']})</div>")
        for kind, label in (("image", "image"), ("depth", "depth"), ("confidence", "confidence"),
                            ("normals", "normals")):
            if kind in v:
                cells.append(_figure(ws, v[kind], f"{label}", THUMB))
            else:
                cells.append(f"<figure><figcaption class='muted'>no {label} map saved</figcaption></figure>")
    more = (f"<p class='muted'>Showing {len(shown)} of {len(vs)} views; the others: "
            f"{html.escape(', '.join(v['name'] for v in vs[MAX_VIEWS:]))} (previews in depth/, confidence/, "
            "normals/).</p>") if len(vs) > MAX_VIEWS else ""
    legend = ("<p class='muted'>Depth: turbo colour map, near = red, far = blue, black = no estimate. "
              "Confidence: dark = low, white-hot = high. Normals: (n+1)/2 as RGB in the camera frame. Click "
              "a picture for the full-size file.</p>")
    return f"<section><h2>Per view</h2>{legend}<div class='grid'>{''.join(cells)}</div>{more}</section>"


def _results_section(ws: Workspace, rows: list[dict]) -> str:
    state = {r["stage"]: r for r in rows}
    figs = []
    if ws.path("fuse", "preview.png").exists():
        s = (state["fuse"].get("manifest") or {}).get("stats", {})
        figs.append(_figure(ws, "fuse/preview.png",
                            f"Fused cloud: {s.get('points', 0):,} points (fused.ply); "
                            "left: first view, right: orbited 30°", 1200, "wide"))
    if ws.path("mesh", "preview.png").exists():
        s = (state["mesh"].get("manifest") or {}).get("stats", {})
        figs.append(_figure(ws, "mesh/preview.png", f"Mesh: {s.get('triangles', 0):,} triangles, "
                            f"{s.get('vertices', 0):,} vertices (mesh.ply)", 1200, "wide"))
    if not figs:
        return ""
    return "<section><h2>Cloud and mesh</h2>" + "".join(figs) + "</section>"


def _eval_section(ws: Workspace) -> str:
    reps = collect.evaluations(ws)
    if not reps:
        return ""
    from ..evaluate.report import TITLES, rows

    parts = []
    for rep in reps:
        try:
            heads, body = rows(rep)
        except (KeyError, IndexError, TypeError):
            continue  # a report from another version: still linked below
        table = ("<table><tr>" + "".join(f"<th>{html.escape(h)}</th>" for h in heads) + "</tr>"
                 + "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>" for r in body)
                 + "</table>")
        title = TITLES.get(rep.get("benchmark"), rep.get("benchmark", ""))
        plots = "".join(_figure(ws, p, Path(p).name, 600) for p in rep["plots"])
        parts.append(f"<h3>{html.escape(title)} <span "
                     f"class='muted'>({html.escape(rep['folder'])}/report.json)</span></h3>{table}<div "
                     f"class='two'>{plots}</div>")
    return "<section><h2>Evaluation</h2>" + "".join(parts) + "</section>"


def _pictures(ws: Workspace, rows: list[dict]) -> str:
    """The sections made of pictures (the costly part: every thumbnail is decoded and re-encoded)."""
    return _results_section(ws, rows) + _sfm_section(ws, rows) + _views_section(ws) + _eval_section(ws)


def inputs_signature(ws: Workspace) -> str:
    """A digest of what the picture sections are made from: every stage manifest and `gomvs eval`
    report (contents, not times: a manifest is rewritten whenever its stage runs, and whatever a
    stage writes beside it comes with a new manifest)."""
    h = hashlib.sha1(f"report-v{VERSION}".encode())
    files = sorted({*ws.root.glob("*/manifest.json"), *ws.root.glob("*_eval/report.json"),
                    *ws.root.glob("eval_*/report.json")})
    for f in files:
        try:
            h.update(f.relative_to(ws.root).as_posix().encode() + b"\0" + f.read_bytes() + b"\0")
        except OSError:
            h.update(b"?")
    return h.hexdigest()[:16]


def _reuse(ws: Workspace, sig: str) -> str | None:
    """The picture sections of the page already written, when it was made from the same inputs."""
    try:
        old = ws.path("report.html").read_text()
    except (OSError, UnicodeDecodeError):
        return None
    m = re.search(r"<!--pictures (\w+)-->(.*)<!--/pictures-->", old, re.S)
    return m.group(2) if m and m.group(1) == sig else None


def build(ws: Workspace, pictures: str | None = None, sig: str = "") -> str:
    """The page's HTML (reads manifests and files; writes nothing). ``pictures``: the picture
    sections to use instead of making them again (see :func:`write`)."""
    hist = collect.history(ws)
    last = hist[-1] if hist else None
    rows = collect.stages(ws, last.get("started_unix") if last else None)
    done = [r for r in rows if r["state"] != "not run"]
    total = sum(r.get("seconds") or 0 for r in done)
    ran = [r["stage"] for r in rows if r["state"] == "ran"]
    cmd = ("<pre>" + html.escape(shlex.join(last["argv"])) + "</pre>"
           + f"<p class='muted'>started {html.escape(last['started'])}, took {_fmt_s(last.get('seconds'))}; "
           + (f"ran {', '.join(ran)}" if ran else "every stage was a cache hit") + "</p>") if last else ""
    earlier = "".join(f"<li><code>{html.escape(shlex.join(h['argv']))}</code> <span class='muted'>"
                      f"{html.escape(h['started'])}</span></li>" for h in reversed(hist[-8:-1]))
    if earlier:
        cmd += f"<details><summary>earlier commands</summary><ul>{earlier}</ul></details>"
    peak = max((r.get("peak_rss_mb") or 0 for r in done), default=0)
    stages_html = (f"<section><h2>Stages</h2>{_stage_table(rows)}<p class='muted'>Sum of stage times "
                   f"{_fmt_s(total)}; largest peak memory {_fmt_mb(peak or None)}. <i>cached</i>: reused "
                   "from an earlier run with the same key; <i>stale</i>: a stage it reads has changed since, "
                   f"rerun it.</p>{_options_block(rows)}</section>")
    if pictures is None:
        pictures = _pictures(ws, rows)
    body = (f"<section><h2>Command</h2>{cmd or '<p class=muted>no command recorded</p>'}</section>"
            + stages_html + f"<!--pictures {sig or 'none'}-->{pictures}<!--/pictures-->")
    title = f"gomvs report: {ws.root.name}"
    return (f"<!doctype html><html lang='en'><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
            f"<meta name='viewport' "
            f"content='width=device-width,initial-scale=1'><style>{CSS}</style></head><body><header>"
            f"<h1>{html.escape(title)}</h1><div class='sub'>{html.escape(str(ws.root))}</div></header>"
            f"<main>{body}</main></body></html>")


def write(ws: Workspace | Path) -> Path:
    """Write WS/report.html from the workspace as it stands; returns its path.

    The command and the stage table (cheap, and they change with every command: the last command,
    ran/cached) are always made again; the picture sections only when a manifest or eval report
    changed since the page was written, so a fully cached rerun does not re-encode every thumbnail."""
    ws = ws if isinstance(ws, Workspace) else Workspace(ws)
    out = ws.path("report.html")
    sig = inputs_signature(ws)
    atomic_write_bytes(out, build(ws, _reuse(ws, sig), sig).encode())
    return out


__all__ = ["build", "inputs_signature", "write"]
