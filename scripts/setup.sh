#!/usr/bin/env bash
# Idempotent install into .venv from the lock file (a warm rerun takes a couple of seconds).
# A fresh machine needs only Python 3.11, pip, gcc and the Mesa EGL libraries.
set -euo pipefail
cd "$(dirname "$0")/.."

# open3d-cpu (the classical baseline) needs libusb at import time.
if ! ldconfig -p 2>/dev/null | grep -q libusb-1.0.so.0; then
  if command -v apt-get >/dev/null && [ "$(id -u)" = 0 ]; then
    apt-get update -q >/dev/null && apt-get install -y -q libusb-1.0-0 >/dev/null
  else
    echo "setup: the system library libusb-1.0-0 is missing; install it (e.g. 'sudo apt-get install libusb-1.0-0')" >&2
    exit 1
  fi
fi

python3 -m uv --version >/dev/null 2>&1 || python3 -m pip install -q uv
# Precompiled bytecode: this environment may set PYTHONDONTWRITEBYTECODE, and compiling torch on
# every import costs ~10 s per process.
python3 -m uv sync --frozen --extra dev --extra ray --quiet --compile-bytecode
