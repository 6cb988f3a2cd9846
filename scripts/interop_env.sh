#!/usr/bin/env bash
# The LeRobot interop environment: LeRobot 0.4.4 with its own torch, in a venv of its own outside the
# repository (never the project's venv: LeRobot pins torch < 2.11 against the project's 2.13).
# Installed as a new user would: `pip install lerobot==0.4.4`; then this clone's simulator (no torch:
# the `sim` extra), for scripts/act_baseline.py. Prints the venv's python on success.
#   EXPRES_INTEROP_VENV   where the venv lives (default ~/.cache/expres/lerobot-0.4.4)
#   EXPRES_INTEROP_TORCH_INDEX   an index with CPU builds of torch 2.10 (for example
#                                https://download.pytorch.org/whl/cpu), tried first when set
set -euo pipefail
venv="${EXPRES_INTEROP_VENV:-$HOME/.cache/expres/lerobot-0.4.4}"
repo="$(cd "$(dirname "$0")/.." && pwd)"
if [ -x "$venv/bin/python" ] && "$venv/bin/python" -c "import lerobot, av, mujoco" 2>/dev/null; then
  # The simulator from this clone (another clone may have set the venv up).
  PIP_CONSTRAINT="" "$venv/bin/pip" install --quiet --no-deps -e "$repo" >&2
  echo "$venv/bin/python"
  exit 0
fi
python3 -m venv "$venv"
"$venv/bin/pip" install --quiet --upgrade pip >&2
if [ -n "${EXPRES_INTEROP_TORCH_INDEX:-}" ]; then
  # A CPU build of torch is a tenth of the CUDA one; when the index has it, lerobot reuses it.
  "$venv/bin/pip" install --quiet --index-url "$EXPRES_INTEROP_TORCH_INDEX" "torch==2.10.*" "torchvision" >&2 || true
fi
# This machine's pip constraints cap torch for the project; LeRobot needs its own pin, so they are lifted
# for this venv only.
PIP_CONSTRAINT="" "$venv/bin/pip" install --quiet "lerobot==0.4.4" >&2
PIP_CONSTRAINT="" "$venv/bin/pip" install --quiet -e "$repo[sim]" >&2
"$venv/bin/python" -c "import lerobot, av, torch; print('lerobot', lerobot.__version__, 'torch', torch.__version__, file=__import__('sys').stderr)"
echo "$venv/bin/python"
