"""`gomvs` command group. Every command lives in ``gomvs_cli/commands/<name>.py``."""

from __future__ import annotations

import errno
import importlib
import sys
import time
import traceback
from pathlib import Path

import click

from pipelines import __version__, log
from pipelines.errors import GomvsError

from .commands.common import REPORT_KEY

# command name -> its module in gomvs_cli/commands, imported only when that command runs (or --help
# lists them all): `gomvs eval` no longer loads every stage (0.1-0.3 s of start-up under load)
COMMANDS = {"reconstruct": "reconstruct", "sfm": "sfm", "import": "import_scene", "normals": "normals",
            "depth": "depth", "fuse": "fuse", "mesh": "mesh", "eval": "evaluate", "train": "train",
            "synth": "synth"}


class GomvsGroup(click.Group):
    """Turns domain errors into one line on stderr and a non-zero exit, never a traceback; loads
    each command's module on first use (COMMANDS)."""

    def list_commands(self, ctx: click.Context) -> list[str]:
        return sorted({*self.commands, *COMMANDS})

    def get_command(self, ctx: click.Context, name: str) -> click.Command | None:
        if name not in self.commands and name in COMMANDS:
            try:
                module = importlib.import_module(f"gomvs_cli.commands.{COMMANDS[name]}")
            except ImportError as e:  # a broken install: --help lists it as such, running it says one line
                return _unloadable(name, f"{e.__class__.__name__}: {e}")
            self.add_command(module.command, name)
        return self.commands.get(name)

    def parse_args(self, ctx: click.Context, args: list[str]) -> list[str]:
        ctx.meta["gomvs.argv"] = list(args)  # for the report's "command" (CliRunner passes no sys.argv)
        return super().parse_args(ctx, args)

    def invoke(self, ctx: click.Context):
        started = time.time()
        try:
            result = super().invoke(ctx)
            _refresh_report(ctx, started)
            return result
        except (click.exceptions.ClickException, click.exceptions.Exit, click.exceptions.Abort):
            raise  # click's own usage errors, --help and exits keep their behaviour
        except GomvsError as e:
            click.echo(f"error: {e}", err=True)
            ctx.exit(e.exit_code)
        except KeyboardInterrupt:
            click.echo("interrupted: finished work (per-view results, COLMAP steps) is kept; rerun the same "
                       "command to resume", err=True)
            ctx.exit(130)
        except MemoryError:
            click.echo("error: out of memory; lower --max-size or the number of views", err=True)
            ctx.exit(1)
        except OSError as e:
            if e.errno not in _CANNOT_WRITE:
                self._internal(ctx, e)
            if log.verbose():
                traceback.print_exc()
            where = e.filename or ctx.meta.get("gomvs.workspace") or "a file"
            click.echo(f"error: cannot write {where}: {e.strerror}; what was finished before is kept "
                       "(a rerun resumes it); free disk space or make the folder writable, then rerun the "
                       "same command",
                       err=True)
            ctx.exit(1)
        except Exception as e:
            self._internal(ctx, e)

    @staticmethod
    def _internal(ctx: click.Context, e: Exception):
        """An unexpected failure still gets one line unless -v asks for detail."""
        if log.verbose():
            traceback.print_exc()
        click.echo(f"internal error: {e.__class__.__name__}: {e} (rerun with -v for the traceback)", err=True)
        ctx.exit(1)


def _unloadable(name: str, why: str) -> click.Command:
    def fail() -> None:
        raise click.ClickException(f"`gomvs {name}` cannot load ({why}); reinstall gomvs with its "
                                   "dependencies (pip install -e .); the other commands still work")

    return click.Command(name, callback=fail, help=f"(cannot load: {why})", add_help_option=False,
                         context_settings={"ignore_unknown_options": True, "allow_extra_args": True})


# A full disk, a read-only or over-quota folder: the user's to fix, not a bug.
_CANNOT_WRITE = {errno.ENOSPC, errno.EROFS, errno.EDQUOT, errno.EFBIG}


def _refresh_report(ctx: click.Context, started: float) -> None:
    """After a command that worked in a workspace: note the command, rewrite WS/report.html, say where.
    Reads only manifests and files; a failure here never fails the command that succeeded."""
    ws = ctx.meta.get(REPORT_KEY)
    if ws is None or not any(Path(ws).glob("*/manifest.json")):
        return
    from pipelines import report

    t0 = time.time()  # the summary times the refresh itself, not the command before it
    try:
        report.record_command(ws, ["gomvs", *ctx.meta.get("gomvs.argv", sys.argv[1:])], started, t0 - started)
        path = report.write(ws)
    except Exception as e:  # noqa: BLE001 - the report is a convenience; say why it is missing
        log.warn(f"report.html was not refreshed: {e.__class__.__name__}: {e}")
        return
    log.summary("report", "refreshed", time.time() - t0, str(path))


@click.group(cls=GomvsGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="gomvs")
@click.option("-v", "--verbose", is_flag=True,
              help="Show detail: per-view timings, COLMAP's log, tracebacks.")
@click.option("-q", "--quiet", is_flag=True, help="Only warnings and errors.")
def cli(verbose: bool, quiet: bool) -> None:
    """gomvs: photos to a dense, coloured point cloud with GoMVS, and benchmark scores.

    \b
    The chain:  sfm (or import) -> normals -> depth -> fuse -> eval
    One command runs it all:  gomvs reconstruct ./photos -w ws
    Every stage caches its results in the workspace; a rerun redoes only what changed.
    """
    log.setup(verbose=verbose, quiet=quiet)


if __name__ == "__main__":
    cli()
