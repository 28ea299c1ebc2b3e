"""`gomvs depth`."""

import click

from .common import not_built


@click.command("depth", context_settings={"ignore_unknown_options": True, "allow_extra_args": True})
def command() -> None:
    """Not built yet (issue #3)."""
    not_built("depth", 3)
