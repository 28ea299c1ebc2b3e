"""`gomvs sfm`."""

import click

from .common import not_built


@click.command("sfm", context_settings={"ignore_unknown_options": True, "allow_extra_args": True})
def command() -> None:
    """Not built yet (issue #2)."""
    not_built("sfm", 2)
