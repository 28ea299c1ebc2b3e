#!/usr/bin/env bash
# Set-up on a fresh machine: the one system library Open3D's wheel needs (libusb), then gomvs
# with its pinned dependencies and test tools. Safe to rerun.
set -euo pipefail
cd "$(dirname "$0")"
if ! ldconfig -p 2>/dev/null | grep -q "libusb-1.0.so.0"; then
  SUDO=""; [ "$(id -u)" = 0 ] || SUDO="sudo"
  $SUDO apt-get update -qq && $SUDO apt-get install -y -qq libusb-1.0-0 >/dev/null
fi
# Extras: GOMVS_EXTRAS (comma-separated, default "test"); CI adds the ones its tests need.
python3 -m pip install -q -e ".[${GOMVS_EXTRAS:-test}]"
