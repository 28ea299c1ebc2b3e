"""One package logger, rich progress bars and one-line stage summaries."""

from __future__ import annotations

import logging
import sys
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
    if _state["quiet"] or not console.is_terminal:
        yield from items
        return
    columns = (TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
               TimeElapsedColumn(), TimeRemainingColumn())
    with Progress(*columns, console=console, transient=True) as progress:
        task = progress.add_task(description, total=total)
        for item in items:
            yield item
            progress.advance(task)


@contextmanager
def status(message: str) -> Iterator[None]:
    """A spinner for one long step with no natural count (e.g. COLMAP mapping)."""
    if _state["quiet"] or not console.is_terminal:
        logger.debug(message)
        yield
        return
    with console.status(message):
        yield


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
