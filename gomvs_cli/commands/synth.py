"""`gomvs synth`."""

import click

from .common import not_built


@click.command("synth", context_settings={"ignore_unknown_options": True, "allow_extra_args": True})
def command() -> None:
    """Not built yet (issue #2)."""
    not_built("synth", 2)
