#!/usr/bin/env bash
# Sets up a fresh Debian/Ubuntu machine: system libraries for headless MuJoCo, a virtual environment in
# .venv, the CPU build of PyTorch and the project with every extra. Safe to run again.
set -euo pipefail
cd "$(dirname "$0")/.."

if command -v apt-get >/dev/null 2>&1; then
  # EGL on Mesa's software rasteriser renders MuJoCo without a display or GPU.
  missing=""
  for pkg in libegl1 libgl1 libgles2 libegl-mesa0 libgl1-mesa-dri; do
    dpkg -s "$pkg" >/dev/null 2>&1 || missing="$missing $pkg"
  done
  # PostgreSQL server binaries: the memory suite's second backend starts a private throw-away cluster
  # (tests/conftest.py); nothing runs as a system service.
  ls /usr/lib/postgresql/*/bin/initdb >/dev/null 2>&1 || missing="$missing postgresql"
  if [ -n "$missing" ]; then
    sudo_cmd=""
    [ "$(id -u)" = 0 ] || sudo_cmd="sudo"
    $sudo_cmd apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $sudo_cmd apt-get install -y -qq $missing
  fi
fi

[ -x .venv/bin/python ] || python3 -m venv .venv
. .venv/bin/activate
python -m pip install -q --upgrade pip
# CPU build first so no dependency pulls the multi-GB CUDA build (GPU users: see docs/deployment.md "Installs").
python -m pip install -q torch==2.13.0
python -m pip install -q -e ".[dev]"
deactivate
# The robot's install, in its own environment: tests/integration/test_client_install.py checks that it
# holds no torch, FAISS or MuJoCo and that its SDK drives a running service.
[ -x .venv-client/bin/python ] || python3 -m venv .venv-client
.venv-client/bin/python -m pip install -q --upgrade pip
.venv-client/bin/python -m pip install -q --force-reinstall --no-cache-dir ".[client]"
echo "setup done: . .venv/bin/activate"
