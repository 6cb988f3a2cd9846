#!/usr/bin/env bash
# The README's main command: set up, then run the quick experiment on the shipped default policy.
set -euo pipefail
cd "$(dirname "$0")/.."
./scripts/setup.sh
. .venv/bin/activate
export MUJOCO_GL="${MUJOCO_GL:-egl}" HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1
expres experiment --quick "$@"
