"""Options and helpers shared by the commands."""

from __future__ import annotations

from pathlib import Path

import click

from pipelines.errors import GomvsError, NotBuiltError
from pipelines.io import parse_id_list
from pipelines.workspace import Workspace

workspace_option = click.option(
    "-w", "--workspace", "workspace", type=click.Path(file_okay=False, path_type=Path), required=True,
    help="Workspace folder for this scene (created if missing).")
force_option = click.option("--force", is_flag=True, help="Rerun this stage even if its cache key matches.")


def _remember_verify(ctx: click.Context, _param, value: bool) -> bool:
    ctx.meta["gomvs.verify"] = value  # read by open_workspace: no extra argument in every command
    return value


verify_option = click.option(
    "--verify", is_flag=True, expose_value=False, callback=_remember_verify,
    help="Check the content digest of every cached output (not only its size and time); "
         "recompute what changed.")


def open_workspace(path: Path) -> Workspace:
    if path.exists() and not path.is_dir():
        raise GomvsError(f"{path}: the workspace path is a file; give a folder")
    ctx = click.get_current_context(silent=True)
    return Workspace(path, verify=bool(ctx and ctx.meta.get("gomvs.verify")))


def parse_views(spec: str | None) -> list[int] | None:
    """'0,3,5-8' -> [0, 3, 5, 6, 7, 8]."""
    if not spec:
        return None
    try:
        return parse_id_list(spec)
    except ValueError:
        raise GomvsError(f"--views '{spec}': expected ids like 0,3,5-8") from None


def not_built(command: str, issue: int) -> None:
    raise NotBuiltError(f"`gomvs {command}` is not built yet (tracked in issue #{issue}); nothing was written")
