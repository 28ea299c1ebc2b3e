"""`gomvs train`."""

import click

from .common import not_built


@click.command("train", context_settings={"ignore_unknown_options": True, "allow_extra_args": True})
def command() -> None:
    """Not built yet (issue #8)."""
    not_built("train", 8)
