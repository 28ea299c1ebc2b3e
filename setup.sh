#!/usr/bin/env bash
# Set-up on a fresh machine: the one system library Open3D's wheel needs (libusb), then gomvs
# with its pinned dependencies and test tools, in a project virtual environment. Safe to rerun.
#
# Where it installs: into the active virtual environment when there is one (.venv then links to it),
# otherwise into ./.venv, created with $GOMVS_PYTHON (default python3). A distribution's own Python
# (Debian 12, Ubuntu 24.04) refuses `pip install` outside a venv (PEP 668), so the README's commands
# run through .venv/bin/ and work the same either way.
set -euo pipefail
cd "$(dirname "$0")"
SUDO=""; [ "$(id -u)" = 0 ] || SUDO="sudo"
apt_install() { $SUDO apt-get update -qq && $SUDO apt-get install -y -qq "$@" >/dev/null; }
if ! ldconfig -p 2>/dev/null | grep -q "libusb-1.0.so.0"; then
  apt_install libusb-1.0-0
fi
PY="${GOMVS_PYTHON:-python3}"
ACTIVE=$("$PY" -c 'import sys; print(sys.prefix if sys.prefix != sys.base_prefix else "")')
if [ -n "$ACTIVE" ]; then
  [ -e .venv ] || ln -s "$ACTIVE" .venv
else
  if [ ! -x .venv/bin/python ]; then
    # Debian ships venv's pip bootstrap (ensurepip) in a separate package.
    "$PY" -c 'import ensurepip' 2>/dev/null || apt_install python3-venv
    "$PY" -m venv .venv
  fi
fi
# Extras: GOMVS_EXTRAS (comma-separated, default "test"); CI adds the ones its tests need.
.venv/bin/python -m pip install -q -e ".[${GOMVS_EXTRAS:-test}]"
