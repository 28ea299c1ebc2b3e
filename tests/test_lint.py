"""`ruff check` over the repository is clean (pyproject.toml's [tool.ruff]: pyflakes, pycodestyle with
lines <= 110 columns, isort, bugbear). ruff comes with the test extra; without it the test is skipped."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def test_ruff_check_is_clean():
    ruff = pytest.importorskip("ruff.__main__", reason="ruff is installed by the test extra")
    p = subprocess.run([ruff.find_ruff_bin(), "check", "--no-cache", "--output-format", "concise", str(REPO)],
                       capture_output=True, text=True, cwd=REPO)
    # a line over 110 columns: wrap it (or, for a file not wrapped yet, list it in per-file-ignores)
    assert p.returncode == 0, p.stdout + p.stderr
