"""`gomvs fuse`."""

import click

from .common import not_built


@click.command("fuse", context_settings={"ignore_unknown_options": True, "allow_extra_args": True})
def command() -> None:
    """Not built yet (issue #6)."""
    not_built("fuse", 6)
