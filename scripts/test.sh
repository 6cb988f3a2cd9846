#!/usr/bin/env bash
# The test command (README): the whole suite. pytest exits 5 when it collected nothing; that is a failure.
set -uo pipefail
cd "$(dirname "$0")/.."
[ -f .venv/bin/activate ] && . .venv/bin/activate
export MUJOCO_GL="${MUJOCO_GL:-egl}" HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1
# The memory suite runs on SQLite and on PostgreSQL: here a PostgreSQL that cannot start fails the run.
export EXPRES_TEST_POSTGRES="${EXPRES_TEST_POSTGRES:-require}"
# The habits of CONTRIBUTING.md, enforced: lint, format and types first (seconds), then the suite.
python -m ruff check . || exit 1
python -m ruff format --check . || exit 1
# mypy reads its paths from pyproject.toml ([tool.mypy] files, mypy_path): the src trees.
python -m mypy || exit 1
python -m pytest "$@"
status=$?
if [ "$status" -eq 5 ]; then
  echo "pytest collected no tests: failing" >&2
  exit 1
fi
exit "$status"
