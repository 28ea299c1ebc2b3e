"""The report's PNG plots, drawn by matplotlib in a helper process started before scoring.

Why a process: importing matplotlib and laying out two figures is 0.6-0.8 CPU-s, a fifth of an
ETH3D evaluation at 2 M points, and it can only start once the scores exist. The helper imports
matplotlib while the evaluator scores (on the other core: most of scoring is one thread), then
draws while the coloured clouds are written. A thread would not do: the import holds the GIL.

This file is also the helper's program: it imports only the standard library at the top (no
``pipelines``: the helper starts in 0.1 s), so :class:`Plotter` runs it by path.

A spec is {"title", "xlabel", "ylabel", "x", "series": {label: ys}, "logx"?, "vlines"?}; the helper
gets [[spec, png path], ...] as JSON on stdin and answers one JSON line per plot on stdout:
{"ok": true}, {"missing": true} (no matplotlib) or {"errno", "strerror", "filename"} (a failed write).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path


def draw(spec: dict, path: Path) -> bool:
    """Draw ``spec`` into ``path`` (written whole, through a temp file); False without matplotlib."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # plots are an extra: scores and clouds do not need them
        return False
    path = Path(path)
    fig, ax = plt.subplots(figsize=(6.4, 4.2), dpi=110)
    for label, ys in spec["series"].items():
        ax.plot(spec["x"], ys, label=label, marker="o" if len(spec["x"]) <= 12 else None)
    for v in spec.get("vlines", []):
        ax.axvline(v["x"], color="grey", linestyle="--", linewidth=1, label=v.get("label"))
    if spec.get("logx"):
        ax.set_xscale("log")
    ax.set(title=spec["title"], xlabel=spec["xlabel"], ylabel=spec["ylabel"], ylim=(0, 1.02))
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    tmp = path.with_name(f".{path.stem}.tmp.png")
    fig.savefig(tmp)
    plt.close(fig)
    tmp.replace(path)
    return True


def _json_default(o):
    if hasattr(o, "tolist"):  # numpy arrays and scalars
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(type(o))


# The helper's first lines: drop the working folder from the path (-c puts it first; a file there
# must not shadow a module matplotlib imports), then run this file as __main__.
_BOOT = "import runpy, sys; sys.path.pop(0); runpy.run_path(sys.argv[1], run_name='__main__')"


class Plotter:
    """A helper process drawing plots; :meth:`draw` at most once, :meth:`close` always.

    The helper is in its own session: a Ctrl-C at the terminal reaches only the evaluator, which
    kills it. If the helper cannot start or dies, the plots are drawn here instead (same images)."""

    def __init__(self) -> None:
        self.proc: subprocess.Popen | None = None
        if sys.executable:  # (empty in an embedded interpreter: then the plots are drawn here)
            try:
                self.proc = subprocess.Popen([sys.executable, "-c", _BOOT, __file__], stdin=subprocess.PIPE,
                                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                             start_new_session=True)
            except OSError:
                pass
        self.jobs: list[tuple[dict, Path]] = []

    def send(self, jobs: list[tuple[dict, Path]]) -> None:
        """Start drawing ``jobs`` [(spec, png path)]; :meth:`results` says how each went."""
        self.jobs = [(spec, Path(path)) for spec, path in jobs]
        if self.proc is None:
            return
        try:
            self.proc.stdin.write(json.dumps([[s, str(p)] for s, p in self.jobs], default=_json_default))
            self.proc.stdin.close()
        except (OSError, ValueError):  # the helper is gone: results() draws here
            pass
        self.proc.stdin = None  # closed: communicate() must not flush it

    def results(self, draw_here) -> list[bool]:
        """Per job: drawn (True) or matplotlib missing (False). A failed write raises its OSError;
        a plot the helper did not answer for is drawn by ``draw_here(spec, path) -> bool``."""
        answers: list[dict] = []
        if self.proc is not None:
            try:
                out, _ = self.proc.communicate(timeout=600)
                answers = [json.loads(line) for line in out.splitlines() if line.startswith("{")]
            except (OSError, ValueError, subprocess.TimeoutExpired):
                answers = []
            finally:
                self.close()
        done = []
        for k, (spec, path) in enumerate(self.jobs):
            a = answers[k] if k < len(answers) else None
            if a is not None and "errno" in a:
                raise OSError(a["errno"], a["strerror"], a["filename"])
            done.append(bool(a["ok"]) if a is not None and "ok" in a else
                        False if a is not None and a.get("missing") else draw_here(spec, path))
        return done

    def close(self) -> None:
        """Stop the helper if it still runs (an evaluation that failed never sends it work)."""
        proc, self.proc = self.proc, None
        if proc is not None:
            if proc.poll() is None:
                proc.kill()
            proc.wait()
            for f in (proc.stdin, proc.stdout, proc.stderr):
                if f is not None and not f.closed:
                    f.close()


def _serve() -> None:
    """The helper: import matplotlib now (the parent is still scoring), then draw what stdin asks."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot  # noqa: F401
    except ImportError:
        pass
    jobs = json.loads(sys.stdin.read() or "[]")
    for spec, path in jobs:
        try:
            ans = {"ok": True} if draw(spec, Path(path)) else {"missing": True}
        except OSError as e:
            ans = {"errno": e.errno, "strerror": e.strerror or str(e), "filename": e.filename or path}
        print(json.dumps(ans), flush=True)


if __name__ == "__main__":
    _serve()
    os._exit(0)  # the parent has the answers; skip matplotlib's exit handlers
