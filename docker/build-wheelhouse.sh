#!/usr/bin/env bash
# Collect every wheel the image installs into build/wheelhouse, on the host, before `docker build`.
#
# The Dockerfile installs with `pip --no-index --find-links`, so the build needs no network and no
# TLS to a package index (which fails inside a build on machines with a private CA), and two builds from
# the same wheelhouse install the same bytes. The host's Python minor version must match the image's
# (3.11 for python:3.11-slim and for docker/build-base-image.sh on bookworm); the script refuses otherwise.
#
#   docker/build-wheelhouse.sh                      # -> build/wheelhouse/*.whl
#
# Environment: PYTHON (python3; use the project's venv), WHEELHOUSE (build/wheelhouse),
# EXTRAS (client,server,sim,postgres), IMAGE_PYTHON (3.11).
# torch is pinned by pyproject.toml (torch==2.13.0); pip's normal configuration decides which build of it
# is fetched (the CPU wheel where find-links points at one, see docs/deployment.md "Installs").
set -euo pipefail

REPO_ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
PYTHON="${PYTHON:-python3}"
WHEELHOUSE="${WHEELHOUSE:-${REPO_ROOT}/build/wheelhouse}"
EXTRAS="${EXTRAS:-client,server,sim,postgres}"
IMAGE_PYTHON="${IMAGE_PYTHON:-3.11}"

host_python="$("${PYTHON}" -c 'import sys; print("%d.%d" % sys.version_info[:2])')"
if [[ "${host_python}" != "${IMAGE_PYTHON}" ]]; then
    echo "build-wheelhouse.sh: ${PYTHON} is Python ${host_python}, the image runs ${IMAGE_PYTHON};" \
        "compiled wheels would not install. Set PYTHON to a ${IMAGE_PYTHON} interpreter." >&2
    exit 1
fi

mkdir -p "${WHEELHOUSE}"
# The requirements come straight from pyproject.toml rather than from building the project, so the
# wheelhouse does not depend on the working tree's code being importable or buildable right now.
requirements="${WHEELHOUSE}/requirements.txt"
"${PYTHON}" - "${REPO_ROOT}/pyproject.toml" "${EXTRAS}" >"${requirements}" <<'PY'
import sys
import tomllib

with open(sys.argv[1], "rb") as f:
    project = tomllib.load(f)["project"]
optional = project.get("optional-dependencies", {})
wanted, seen, requirements = list(sys.argv[2].split(",")), set(), list(project["dependencies"])
while wanted:
    extra = wanted.pop()
    if extra in seen:
        continue
    if extra not in optional:
        sys.exit(f"pyproject.toml has no optional dependency group {extra!r}")
    seen.add(extra)
    for requirement in optional[extra]:
        name, _, rest = requirement.partition("[")
        if name.strip() == project["name"]:  # a group that includes others: expres-vla[client,sim]
            wanted += rest.split("]")[0].split(",")
        else:
            requirements.append(requirement)
print("\n".join(sorted(set(requirements))))
PY
echo "==> wheels for $(wc -l <"${requirements}") requirements of expres-vla[${EXTRAS}] into ${WHEELHOUSE}"
# The build backend (pyproject's build-system, with its dependencies): the Dockerfile builds the project
# itself from the copied source, and build isolation finds it in the wheelhouse.
backend="$("${PYTHON}" -c 'import sys, tomllib; print(*tomllib.load(open(sys.argv[1], "rb"))["build-system"]["requires"])' "${REPO_ROOT}/pyproject.toml")"
# shellcheck disable=SC2086  # one argument per requirement
"${PYTHON}" -m pip wheel --wheel-dir "${WHEELHOUSE}" -r "${requirements}" ${backend}
count="$(find "${WHEELHOUSE}" -name '*.whl' | wc -l)"
echo "==> ${count} wheels, $(du -sh "${WHEELHOUSE}" | cut -f1)"
