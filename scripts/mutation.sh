#!/usr/bin/env bash
# The mutation check of the core modules ([tool.mutmut] in pyproject.toml), e.g.
#   scripts/mutation.sh run --max-children 2 "expres.services.trainer.gate.*"; scripts/mutation.sh results
# mutmut knows one src tree, `src/`, and names each mutant by its path under it; the project has three
# (schemas/src, clients/src, services/src). So mutmut runs in build/mutation/, a src/ layout whose
# expres/<folder> are links to the trees: its mutant names are then the import names, and its copies in
# mutants/src are what the tests import (mutmut puts that first on the path).
set -euo pipefail
cd "$(dirname "$0")/.."
[ -f .venv/bin/activate ] && . .venv/bin/activate
stage=build/mutation
mkdir -p "$stage/src/expres"
for folder in schemas clients services; do
  ln -sfn "../../../../$folder/src/expres/$folder" "$stage/src/expres/$folder"
done
ln -sfn ../../tests "$stage/tests"
ln -sfn ../../pyproject.toml "$stage/pyproject.toml"
cd "$stage"
exec python -m mutmut "$@"
