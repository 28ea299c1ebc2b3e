"""`gomvs reconstruct`."""

import click

from .common import not_built


@click.command("reconstruct", context_settings={"ignore_unknown_options": True, "allow_extra_args": True})
def command() -> None:
    """Not built yet (issue #2)."""
    not_built("reconstruct", 2)
