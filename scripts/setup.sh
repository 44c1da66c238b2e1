#!/usr/bin/env bash
# Set up vbm in ./.venv: Debian packages Open3D needs, then vbm and its test dependencies.
# Idempotent; safe to run again. Usage: scripts/setup.sh
set -euo pipefail
cd "$(dirname "$0")/.."
if [ "$(uname -s)" = Linux ] && ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
    if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
        echo "setup: installing libusb-1.0-0 (needed by Open3D)" >&2
        apt-get update -qq >/dev/null && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 >/dev/null
    else
        echo "setup: Open3D needs libusb-1.0: run 'sudo apt-get install libusb-1.0-0' and try again" >&2
        exit 1
    fi
fi
PY=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q -e '.[test,batch]'
