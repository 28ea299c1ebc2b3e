"""Options and helpers shared by the commands."""

from __future__ import annotations

import json
from pathlib import Path

import click

from pipelines.errors import GomvsError, NotBuiltError
from pipelines.io import parse_id_list
from pipelines.parallel import ParallelConf, parse_workers
from pipelines.workspace import Workspace

REPORT_KEY = "gomvs.workspace"  # ctx.meta entry: the workspace whose report.html the CLI refreshes


def remember_workspace(path: Path | None) -> None:
    """Note the workspace this command works in, so the CLI refreshes its report when it succeeds."""
    ctx = click.get_current_context(silent=True)
    if ctx is not None and path is not None:
        ctx.meta[REPORT_KEY] = Path(path)


def _remember(ctx: click.Context, param, value):
    remember_workspace(value)
    return value


workspace_option = click.option(
    "-w", "--workspace", "workspace", type=click.Path(file_okay=False, path_type=Path), required=True,
    callback=_remember, help="Workspace folder for this scene (created if missing).")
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
    if ctx is not None:  # the CLI names it when a write fails without a file name (a full disk)
        ctx.meta["gomvs.workspace"] = str(path)
    return Workspace(path, verify=bool(ctx and ctx.meta.get("gomvs.verify")))


def parse_views(spec: str | None) -> list[int] | None:
    """'0,3,5-8' -> [0, 3, 5, 6, 7, 8]."""
    if not spec:
        return None
    try:
        ids = parse_id_list(spec)
    except ValueError:
        raise GomvsError(f"--views '{spec}': expected ids like 0,3,5-8") from None
    for part in spec.split(","):
        a, _, b = part.partition("-")
        if b and int(b) < int(a):
            raise GomvsError(f"--views '{spec}': the range {part} is empty (it ends before it starts); "
                             f"write {b}-{a}")
    if not ids:
        raise GomvsError(f"--views '{spec}': no view ids given; e.g. --views 0,3,5-8")
    return ids


def parse_method_options(pairs: tuple[str, ...]) -> dict:
    """('pm_pixels=30000', 'pm_check=true') -> {'pm_pixels': 30000, 'pm_check': True}.

    Values are JSON where they parse as JSON (numbers, true/false, [lists]), else strings; the depth
    stage checks the names against the method's options (ClassicConf) before it writes anything."""
    out = {}
    for kv in pairs:
        key, eq, value = kv.partition("=")
        if not eq or not key.strip():
            raise GomvsError(f"--option '{kv}': expected NAME=VALUE, e.g. --option pm_pixels=30000")
        try:
            out[key.strip()] = json.loads(value)
        except json.JSONDecodeError:
            out[key.strip()] = value
    return out


method_option = click.option(
    "--option", "method_options", multiple=True, metavar="NAME=VALUE",
    help="An option of the training-free depth method (a ClassicConf field, repeatable), e.g. "
         "--option pm_pixels=30000 --option pm_check=true for the previous, faster defaults.")


def not_built(command: str, issue: int) -> None:
    raise NotBuiltError(f"`gomvs {command}` is not built yet (tracked in issue #{issue}); "
                        "nothing was written")


def parallel_options(f):
    """--workers / --threads / --ray for the per-view stages (normals, depth, reconstruct)."""
    f = click.option("--ray", "ray_address", default=None, metavar="auto|HOST:PORT",
                     help="Run each view as a task on a Ray cluster: auto = RAY_ADDRESS, else the cluster "
                          "`ray start` made here. The workspace must be on storage every node mounts at the "
                          "same path. Needs the ray extra: pip install -e \".[ray]\".")(f)
    f = click.option("--threads", type=int, default=0, show_default=True,
                     help="torch threads per worker (0 = the cores divided among the workers).")(f)
    f = click.option("--workers", default="auto", show_default=True, metavar="N|auto",
                     help="Local worker processes computing views in parallel (auto = one per core at "
                          "--threads each, as many as the free memory holds at 2 GB each, 1 on a GPU). "
                          "Results are the same as with 1.")(f)
    return f


def parallel_conf(workers: str, threads: int, ray_address: str | None) -> ParallelConf:
    if ray_address is not None and not ray_address.strip():
        raise GomvsError("--ray: give auto or the cluster's HOST:PORT")
    return ParallelConf(workers=parse_workers(workers), threads=threads, ray=ray_address)
