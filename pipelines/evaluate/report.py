"""The evaluation report: terminal table, report.json, report.md, PNG plots, error-coloured PLYs.

A benchmark result is a dict: {"benchmark", "name", "source", "scores", "plots", "vis", ...}.
``plots`` is a list of {"file", "title", "xlabel", "ylabel", "x", "series": {label: ys}, "logx"?,
"vlines"?}; ``vis`` a list of {"file", "xyz" [N,3], "rgb" uint8 [N,3]} or, for clouds coloured by
class, {"file", "xyz", "classes" uint8 [N], "palette" [[r, g, b], ...]}. Everything except the vis
arrays goes into report.json.
"""

from __future__ import annotations

import importlib.util
import json
import math
import sys
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from .. import __version__, io, log
from . import native
from .plots import draw as _draw

# (key, heading, format) of the summary columns per benchmark
COLUMNS = {
    "dtu": [("accuracy", "acc.", "{:.4f}"), ("completeness", "comp.", "{:.4f}"),
            ("overall", "overall", "{:.4f}"),
            ("accuracy_median", "acc. med.", "{:.4f}"), ("completeness_median", "comp. med.", "{:.4f}"),
            ("n_reduced", "points", "{:d}"), ("n_in_mask", "in mask", "{:d}")],
    "tnt": [("tau", "tau (m)", "{:.4f}"), ("precision", "precision", "{:.4f}"),
            ("recall", "recall", "{:.4f}"),
            ("fscore", "F-score", "{:.4f}"), ("n_source", "rec. points", "{:d}"),
            ("n_target", "GT points", "{:d}")],
    "gt_depth": [("views", "views", "{:d}"), ("coverage", "coverage", "{:.4f}"),
                 ("abs_mean", "abs. err", "{:.5g}"),
                 ("abs_median", "abs. median", "{:.5g}"), ("rel_mean", "rel. err", "{:.5f}"),
                 ("rmse", "RMSE", "{:.5g}")],
}


TITLES = {"dtu": "DTU (mm; points = after the 0.2 mm reduction)", "eth3d": "ETH3D",
          "tnt": "Tanks and Temples", "gt_depth": "depth maps vs GT depth"}


def _fmt(fmt: str, v) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return fmt.format(int(v) if fmt.endswith("d}") else v)


def _dtu_mean(results: list[dict]) -> dict | None:
    if len(results) < 2:
        return None
    keys = ("accuracy", "completeness", "overall")
    return {k: float(np.mean([r["scores"][k] for r in results])) for k in keys}


def rows(rep: dict) -> tuple[list[str], list[list[str]]]:
    """The summary table as (headings, rows of strings), shared by the terminal and Markdown."""
    kind = rep["benchmark"]
    if kind == "eth3d":
        heads = ["scene", "tolerance (m)", "accuracy", "completeness", "F1"]
        out = []
        for r in rep["results"]:
            s = r["scores"]
            for t, a, c, f in zip(s["tolerances"], s["accuracy"], s["completeness"], s["f1"]):
                out.append([r["name"], f"{t:g}", f"{a:.6f}", f"{c:.6f}", f"{f:.6f}"])
        return heads, out
    cols = list(COLUMNS[kind])
    if kind == "gt_depth":
        extra = [k for k in rep["results"][0]["scores"] if k.startswith(("within_", "rel_within_"))]
        cols += [(k, k.replace("rel_within_", "rel<").replace("within_", "abs<"), "{:.4f}") for k in extra]
    heads = ["name"] + [h for _, h, _ in cols]
    out = [[r["name"]] + [_fmt(f, r["scores"].get(k)) for k, _, f in cols] for r in rep["results"]]
    if rep.get("mean"):
        out.append(["mean"] + [_fmt(f, rep["mean"].get(k)) for k, _, f in cols])
    return heads, out


def _rich_table(heads: list[str], body: list[list[str]], sections: bool = True) -> Table:
    from rich import box

    table = Table(box=box.SIMPLE_HEAD, pad_edge=False)
    for i, h in enumerate(heads):
        table.add_column(h, justify="left" if i == 0 else "right", no_wrap=True)
    for r in body:
        table.add_row(*r, end_section=sections and r[0] == "mean")
    return table


def _width(table: Table) -> int:
    """Columns the table takes when nothing is squeezed, its edge spaces included: rich fits those
    too, so a table one column too wide for them loses characters of its last heading."""
    from io import StringIO

    wide = Console(width=100_000, file=StringIO(), color_system=None)
    wide.print(table)
    return max((len(line) for line in wide.file.getvalue().splitlines()), default=0)


def print_table(rep: dict, console: Console | None = None) -> None:
    """The scores on stdout (so `gomvs eval ... > scores.txt` keeps them), never cut: one row per
    result if that fits the terminal, else one column per result (metrics as rows), else the
    results stacked as "heading  value" blocks. 80 columns always get every digit."""
    console = console or Console()
    heads, body = rows(rep)
    title = f"gomvs eval: {TITLES[rep['benchmark']]}"
    table = _rich_table(heads, body)
    if _width(table) > console.width:
        flipped = _rich_table([heads[0]] + [r[0] for r in body],
                              [[h] + [r[i] for r in body] for i, h in enumerate(heads) if i], sections=False)
        table = flipped if _width(flipped) <= console.width else None
    console.print(title, highlight=False, crop=False, soft_wrap=True)
    if table is not None:
        console.print(table, crop=False)
    else:
        key_w = max(len(h) for h in heads)
        for r in body:
            console.print("", crop=False)
            for h, v in zip(heads, r):
                console.print(f"  {h:<{key_w}}  {v}", highlight=False, crop=False, soft_wrap=True)
    console.file.flush()  # before the summary line on stderr


def _markdown(rep: dict) -> str:
    heads, body = rows(rep)
    lines = [f"# gomvs eval: {TITLES[rep['benchmark']]}", "", f"gomvs {rep['version']}", "",
             "| " + " | ".join(heads) + " |", "|" + "---|" * len(heads)]
    lines += ["| " + " | ".join(r) + " |" for r in body]
    for r in rep["results"]:
        lines += ["", f"## {r['name']}", "", f"- reconstruction: `{r['source']}`"]
        for k, v in r.get("options", {}).items():
            lines.append(f"- {k}: {v}")
        lines.append(f"- scored in {r['seconds']:.2f} s")
        for key in ("notes",):
            for note in r.get(key, []):
                lines.append(f"- note: {note}")
        for f in r.get("files", []):
            lines.append(f"- `{f}`" if not f.endswith(".png") else f"\n![{f}]({f})")
    return "\n".join(lines) + "\n"


@contextmanager
def _unloaded_modules_hidden(*names: str):
    """Hide modules that are in sys.modules but not loaded yet (pipelines/lazy.py) for the duration.

    matplotlib asks ``sys.modules["torch"].Tensor`` about every value it plots, to unpack tensors;
    a lazily imported torch then loads in full (2-6 s CPU, most of a `gomvs eval`) only to answer
    "no". A loaded module stays visible."""
    lazy = getattr(importlib.util, "_LazyModule", ())  # the class of a lazy module until its first use
    hidden = {n: sys.modules.pop(n) for n in names if isinstance(sys.modules.get(n), lazy)}
    try:
        yield
    finally:
        for n, m in hidden.items():
            sys.modules.setdefault(n, m)


def _plot(spec: dict, path: Path) -> bool:
    """Draw one plot in this process (plots.draw), torch hidden from matplotlib if not loaded yet."""
    with _unloaded_modules_hidden("torch"):
        return _draw(spec, path)


_VERTEX = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")])


def _ply_head(n: int) -> bytes:
    return ("ply\nformat binary_little_endian 1.0\n"
            f"element vertex {n}\n"
            + "".join(f"property {'uchar' if _VERTEX[name] == np.uint8 else 'float'} {name}\n"
                      for name in _VERTEX.names)
            + "end_header\n").encode()


def _write_coloured(path: Path, records: np.ndarray) -> None:
    """A binary PLY of ``records`` [N] (_VERTEX): the header, then the records as they lie in memory."""
    head = _ply_head(len(records))

    def save(tmp: Path) -> None:
        with open(tmp, "wb") as f:
            f.write(head)
            records.tofile(f)

    io.atomic_save(path, save)


def _write_native(path: Path, xyz: np.ndarray, v: dict) -> None:
    """The same file as :func:`_write_coloured`, its records made in C chunk by chunk (no [N] record
    array, colours looked up on the way: 12 ETH3D clouds went from 0.64 to 0.15 CPU-s). Needs the C
    kernels and a little-endian host; ``xyz`` [N,3] float32."""
    if "classes" in v:
        colours = {"classes": v["classes"], "palette": np.asarray(v["palette"], np.uint8)}
    else:
        colours = {"rgb": np.clip(np.asarray(v["rgb"]), 0, 255).astype(np.uint8)}

    def save(tmp: Path) -> None:
        with open(tmp, "wb") as f:
            f.write(_ply_head(len(xyz)))
            f.flush()
            try:
                native.write_vertices(f.fileno(), xyz, **colours)
            except OSError as e:
                raise OSError(e.errno, e.strerror, str(path)) from None

    io.atomic_save(path, save)


def write_vis(result: dict, out: Path, clouds: bool = True, vis: list[dict] | None = None) -> None:
    """Write (if ``clouds``) and drop the result's coloured clouds (or ``vis``, taken from it
    before), recording their file names.

    Clouds that share one coordinate array (ETH3D: the same points at six tolerances) share one
    float32 copy of it. With the C kernels two files are written at a time (each waits on its
    write and fsync, 0.3 s of the 12 ETH3D clouds); without, one record buffer per cloud is filled:
    the coordinates copied in once and only the colour bytes changed per file."""
    files = result.setdefault("files", [])
    todo = [] if not clouds else result.pop("vis", []) if vis is None else vis
    result.pop("vis", None)
    if not todo:
        return
    out.mkdir(parents=True, exist_ok=True)
    if native.lib() is not None and sys.byteorder == "little":
        xyz32 = {id(v["xyz"]): np.ascontiguousarray(v["xyz"], "<f4") for v in todo}
        with ThreadPoolExecutor(2) as ex:
            list(ex.map(lambda v: _write_native(out / v["file"], xyz32[id(v["xyz"])], v), todo))
    else:
        _write_records(todo, out)
    # first, before any plot drawn meanwhile (one list operation: thread-safe)
    files[:0] = [v["file"] for v in todo]


def _write_records(todo: list[dict], out: Path) -> None:
    """numpy path of :func:`write_vis`: one [N] record buffer per cloud, the colours changed per file."""
    buffers: dict[int, np.ndarray] = {}
    for v in todo:
        xyz = v["xyz"]
        if id(xyz) not in buffers:
            records = np.empty(len(xyz), _VERTEX)
            raw = records.view(np.uint8).reshape(len(xyz), _VERTEX.itemsize)
            raw[:, :12] = np.ascontiguousarray(xyz, "<f4").view(np.uint8).reshape(len(xyz), 12)
            buffers = {id(xyz): records}  # one buffer alive at a time
        records = buffers[id(xyz)]
        rgb = records.view(np.uint8).reshape(len(xyz), _VERTEX.itemsize)[:, 12:]
        if "classes" in v:
            rgb[:] = np.asarray(v["palette"], np.uint8)[v["classes"]]
        else:
            rgb[:] = np.clip(np.asarray(v["rgb"]), 0, 255)
        _write_coloured(out / v["file"], records)


def build(results: list[dict], out: Path, kind: str) -> dict:
    """The JSON-able report of ``results`` (what report.json holds), written nowhere."""
    rep = {"benchmark": kind, "version": __version__, "out": str(out),
           "results": [{k: v for k, v in r.items() if k != "vis"} for r in results]}
    if kind == "dtu":
        rep["mean"] = _dtu_mean(results)
    return rep


def write(results: list[dict], out: Path, kind: str, plots: bool = True, wait=None, plotter=None) -> dict:
    """Write plots, report.json and report.md to ``out`` and return the JSON-able report
    (coloured clouds are written before, per result, by :func:`write_vis`; or meanwhile, and
    ``wait()`` then returns when they are done, raising what their writing raised). ``plotter``
    (a started plots.Plotter) draws the plots meanwhile, else they are drawn here."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    jobs = [(r, p) for r in results for p in (r.get("plots", []) if plots else [])]
    for r in results:
        r.setdefault("files", [])
    if plotter is not None:
        plotter.send([(p, out / p["file"]) for _, p in jobs])
    else:
        drawn = [_plot(p, out / p["file"]) for _, p in jobs]
    if wait is not None:
        wait()
    if plotter is not None:
        drawn = plotter.results(_plot)
    for (r, p), ok in zip(jobs, drawn):
        if ok:
            r["files"].append(p["file"])
    missing_mpl = not all(drawn)
    if missing_mpl:
        log.warn("matplotlib is not installed: no PNG plots (pip install matplotlib==3.10.8); the "
                 "curves are in report.json")
    rep = build(results, out, kind)
    io.atomic_write_bytes(out / "report.json", json.dumps(rep, indent=1, default=_json_default).encode())
    io.atomic_write_bytes(out / "report.md", _markdown(rep).encode())
    return rep


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(type(o))
