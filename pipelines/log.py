"""One package logger, rich progress bars and one-line stage summaries."""

from __future__ import annotations

import logging
import os
import sys
import threading
import time
from contextlib import contextmanager
from typing import Iterable, Iterator, TypeVar

from rich.console import Console
from rich.logging import RichHandler
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

T = TypeVar("T")

logger = logging.getLogger("gomvs")
console = Console(stderr=True)
_state = {"verbose": False, "quiet": False}
# Seconds between plain progress lines when stderr is not a terminal (CI logs, `2>&1 | tee`), where
# a progress bar cannot redraw: without them a long stage is silent until it ends.
PROGRESS_EVERY = float(os.environ.get("GOMVS_PROGRESS_SECONDS", "10"))


def setup(verbose: bool = False, quiet: bool = False) -> None:
    """Configure the package logger once (CLI start)."""
    _state["verbose"], _state["quiet"] = verbose, quiet
    logger.handlers.clear()
    handler = RichHandler(console=console, show_path=False, show_time=False, markup=False)
    logger.addHandler(handler)
    logger.setLevel(logging.DEBUG if verbose else (logging.WARNING if quiet else logging.INFO))
    logger.propagate = False


def verbose() -> bool:
    return _state["verbose"]


def track(items: Iterable[T], description: str, total: int | None = None) -> Iterator[T]:
    """Iterate with a rich progress bar on stderr (plain iteration when not a terminal)."""
    if total is None and hasattr(items, "__len__"):
        total = len(items)  # type: ignore[arg-type]
    if _state["quiet"]:
        yield from items
        return
    if not console.is_terminal:
        yield from _plain_track(items, description, total)
        return
    columns = (TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
               TimeElapsedColumn(), TimeRemainingColumn())
    with Progress(*columns, console=console, transient=True) as progress:
        task = progress.add_task(description, total=total)
        for item in items:
            yield item
            progress.advance(task)


def _plain(line: str) -> None:
    console.print(line, highlight=False, markup=False, soft_wrap=True)


def _plain_track(items: Iterable[T], description: str, total: int | None) -> Iterator[T]:
    """One line every PROGRESS_EVERY seconds: done/total, percent, elapsed and remaining time."""
    t0 = last = time.perf_counter()
    done = 0
    for item in items:
        yield item
        done += 1
        now = time.perf_counter()
        if now - last >= PROGRESS_EVERY:
            last = now
            if total:
                left = (now - t0) / done * (total - done)
                _plain(f"{description}: {done}/{total} ({100 * done // total} %), {now - t0:.0f} s, "
                       f"about {left:.0f} s left")
            else:
                _plain(f"{description}: {done} done, {now - t0:.0f} s")


@contextmanager
def status(message: str) -> Iterator[None]:
    """A spinner for one long step with no natural count (e.g. COLMAP mapping); when not a
    terminal, a still-running line every PROGRESS_EVERY seconds (short steps print nothing)."""
    if _state["quiet"]:
        yield
        return
    if console.is_terminal:
        with console.status(message):
            yield
        return
    logger.debug(message)
    stop = threading.Event()
    t0 = time.perf_counter()

    def beat() -> None:
        while not stop.wait(PROGRESS_EVERY):
            _plain(f"{message}: still running, {time.perf_counter() - t0:.0f} s")

    thread = threading.Thread(target=beat, daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join()


def summary(stage: str, what: str, seconds: float, where: str) -> None:
    """The one line each stage prints when it finishes: what, how many, how long, where."""
    if not _state["quiet"]:
        console.print(f"[green]✓[/green] {stage}: {what} in {seconds:.1f} s → {where}", highlight=False, soft_wrap=True)


class Timer:
    def __init__(self) -> None:
        self.t0 = time.perf_counter()

    @property
    def elapsed(self) -> float:
        return time.perf_counter() - self.t0


def warn(message: str) -> None:
    logger.warning(message)


def eprint(message: str) -> None:
    print(message, file=sys.stderr)
