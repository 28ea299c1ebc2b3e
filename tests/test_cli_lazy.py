"""The CLI loads a command's module only when that command runs; a module that cannot load costs
that command one line, not the whole CLI."""

from __future__ import annotations

import subprocess
import sys

from click.testing import CliRunner

from gomvs_cli.main import COMMANDS, cli

_PROBE = """
import sys
from gomvs_cli.main import cli
try:
    cli(sys.argv[1:], standalone_mode=False)
finally:
    print("\\nCOMMANDS=" + ",".join(sorted(m.rsplit(".", 1)[1] for m in sys.modules
                                       if m.startswith("gomvs_cli.commands.") and m != "gomvs_cli.commands.common")))
"""


def _loaded(*args: str) -> list[str]:
    p = subprocess.run([sys.executable, "-c", _PROBE, *args], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    line = [ln for ln in p.stdout.splitlines() if ln.startswith("COMMANDS=")][-1]
    return [m for m in line[len("COMMANDS="):].split(",") if m]


def test_a_command_loads_only_its_own_module():
    assert _loaded("eval", "--help") == ["evaluate"]
    assert _loaded("import", "--help") == ["import_scene"]
    assert _loaded("--help") == sorted(COMMANDS.values())  # the listing needs every command's help line


def test_every_command_is_listed_and_named_as_its_module_says():
    r = CliRunner().invoke(cli, ["--help"])
    assert r.exit_code == 0, r.output
    listed = [ln.split()[0] for ln in r.output.split("Commands:")[1].splitlines() if ln.strip()]
    assert listed == sorted(COMMANDS)
    for name in COMMANDS:
        assert cli.get_command(None, name).name == name


def test_a_command_that_cannot_load_gives_one_line(monkeypatch):
    monkeypatch.delitem(cli.commands, "mesh", raising=False)  # loaded by an earlier test: load anew
    monkeypatch.setitem(sys.modules, "gomvs_cli.commands.mesh", None)  # imports of it now fail
    r = CliRunner().invoke(cli, ["mesh", "-w", "ws", "--depth", "9"])
    assert r.exit_code == 1
    lines = r.output.strip().splitlines()
    assert len(lines) == 1 and "`gomvs mesh` cannot load" in lines[0] and "pip install" in lines[0], r.output
    assert "Traceback" not in r.output
    r = CliRunner().invoke(cli, ["--help"])  # the others are still listed and run
    assert r.exit_code == 0 and "cannot load" in r.output and "eval" in r.output
    assert "mesh" not in cli.commands  # not cached: a fixed install works in the same process
