"""Shared fixtures: the ../shared folder (real data, golden vector) and small helpers."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("GOMP_SPINCOUNT", "10000")  # before torch loads: see gomvs_cli/__init__.py

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("GOMVS_SHARED", REPO.parent / "shared"))


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    if not SHARED.is_dir():
        pytest.skip("../shared is absent (real data and golden vector live there)")
    return SHARED


@pytest.fixture(scope="session")
def repo_dir() -> Path:
    return REPO
