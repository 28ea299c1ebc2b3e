"""`gomvs eval`."""

import click

from .common import not_built


@click.command("eval", context_settings={"ignore_unknown_options": True, "allow_extra_args": True})
def command() -> None:
    """Not built yet (issue #7)."""
    not_built("eval", 7)
