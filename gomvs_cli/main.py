"""`gomvs` command group. Every command lives in ``gomvs_cli/commands/<name>.py``."""

from __future__ import annotations

import traceback

import click

from pipelines import __version__, log
from pipelines.errors import GomvsError

from .commands import depth, evaluate, fuse, import_scene, normals, reconstruct, sfm, synth, train


class GomvsGroup(click.Group):
    """Turns domain errors into one line on stderr and a non-zero exit, never a traceback."""

    def invoke(self, ctx: click.Context):
        try:
            return super().invoke(ctx)
        except (click.exceptions.ClickException, click.exceptions.Exit, click.exceptions.Abort):
            raise  # click's own usage errors, --help and exits keep their behaviour
        except GomvsError as e:
            click.echo(f"error: {e}", err=True)
            ctx.exit(e.exit_code)
        except KeyboardInterrupt:
            click.echo("interrupted: finished per-view results are kept; rerun the same command to resume", err=True)
            ctx.exit(130)
        except MemoryError:
            click.echo("error: out of memory; lower --max-size or the number of views", err=True)
            ctx.exit(1)
        except Exception as e:  # an unexpected failure still gets one line unless -v asks for detail
            if log.verbose():
                traceback.print_exc()
            click.echo(f"internal error: {e.__class__.__name__}: {e} (rerun with -v for the traceback)", err=True)
            ctx.exit(1)


@click.group(cls=GomvsGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="gomvs")
@click.option("-v", "--verbose", is_flag=True, help="Show detail: per-view timings, COLMAP's log, tracebacks.")
@click.option("-q", "--quiet", is_flag=True, help="Only warnings and errors.")
def cli(verbose: bool, quiet: bool) -> None:
    """gomvs: photos to a dense, coloured point cloud with GoMVS, and benchmark scores.

    \b
    The chain:  sfm (or import) -> normals -> depth -> fuse -> eval
    One command runs it all:  gomvs reconstruct ./photos -w ws
    Every stage caches its results in the workspace; a rerun redoes only what changed.
    """
    log.setup(verbose=verbose, quiet=quiet)


for module in (reconstruct, sfm, import_scene, normals, depth, fuse, evaluate, train, synth):
    cli.add_command(module.command)


if __name__ == "__main__":
    cli()
