"""`gomvs normals`."""

import click

from .common import not_built


@click.command("normals", context_settings={"ignore_unknown_options": True, "allow_extra_args": True})
def command() -> None:
    """Not built yet (issue #5)."""
    not_built("normals", 5)
