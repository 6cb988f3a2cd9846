#!/usr/bin/env bash
# End-to-end check of the Docker deployment: `compose up` brings the services to healthy, a `/v1/act`
# call through the published inference port answers with an action chunk, then everything is removed
# (containers, network, volumes). Exit status 0 only if all of that happened.
#
#   docker/smoke.sh                         # builds nothing: run `docker compose build` first
#   SMOKE_BUILD=1 docker/smoke.sh           # build the image first
#
# Environment: SMOKE_SERVICES ("memory inference trainer"; act is checked only when inference is
# among them), SMOKE_PORT_BASE (18000: inference 18000, memory 18001, trainer 18002, so a stack on the
# default ports is left alone), SMOKE_TIMEOUT (seconds to healthy, 300), SMOKE_KEEP=1 (leave it running),
# SMOKE_BUILD=1, plus anything docker-compose.yml reads (EXPRES_IMAGE, EXPRES_BASE_IMAGE, ...).
set -euo pipefail

REPO_ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "${REPO_ROOT}"

SERVICES="${SMOKE_SERVICES:-memory inference trainer}"
PORT_BASE="${SMOKE_PORT_BASE:-18000}"
TIMEOUT="${SMOKE_TIMEOUT:-300}"
PROJECT="${SMOKE_PROJECT:-expres-smoke}"

# Compose v2 (`docker compose`) where the plugin exists, else v1 (`docker-compose`, Debian's package).
if docker compose version >/dev/null 2>&1; then
    compose=(docker compose)
elif command -v docker-compose >/dev/null; then
    compose=(docker-compose)
else
    echo "smoke: neither 'docker compose' nor 'docker-compose' is installed" >&2
    exit 1
fi
compose+=(-p "${PROJECT}" -f docker-compose.yml)

# Removing a container copies nothing but deletes a whole image-sized tree on the vfs storage driver,
# which can take longer than docker-compose v1's default 60 s API timeout.
export COMPOSE_HTTP_TIMEOUT="${COMPOSE_HTTP_TIMEOUT:-600}"
export EXPRES_API_KEY="${EXPRES_API_KEY:-smoke-$(python3 -c 'import secrets; print(secrets.token_hex(8))')}"
export EXPRES_INFERENCE_PUBLISH="127.0.0.1:${PORT_BASE}"
export EXPRES_MEMORY_PUBLISH="127.0.0.1:$((PORT_BASE + 1))"
export EXPRES_TRAINER_PUBLISH="127.0.0.1:$((PORT_BASE + 2))"

log() { echo "[smoke $(date +%H:%M:%S)] $*"; }

teardown() {
    local status=$?
    if [[ "${SMOKE_KEEP:-0}" == 1 ]]; then
        log "SMOKE_KEEP=1: leaving project ${PROJECT} running"
        return
    fi
    if [[ ${status} != 0 ]]; then
        log "failed; last log lines of each service:"
        "${compose[@]}" logs --tail 40 ${SERVICES} || true
    fi
    log "tearing down"
    local attempt output
    for attempt in 1 2 3; do
        if output="$("${compose[@]}" down --volumes --remove-orphans 2>&1)"; then
            return
        fi
        log "down failed (attempt ${attempt}): ${output##*$'\n'}"
    done
}
trap teardown EXIT

if [[ "${SMOKE_BUILD:-0}" == 1 ]]; then
    log "building the image"
    "${compose[@]}" build memory
fi

if [[ -z "${SMOKE_SERVICES:-}" ]]; then
    # A plain `up`, as a user types it: the default services, and nothing from the `gpu` profile.
    log "compose: ${compose[*]} up -d"
    "${compose[@]}" up -d --no-build
    if [[ -n "$("${compose[@]}" ps -q inference-gpu)" ]]; then
        log "a plain 'up' started inference-gpu; it belongs to the gpu profile only"
        exit 1
    fi
else
    log "compose: ${compose[*]} up -d ${SERVICES}"
    # shellcheck disable=SC2086  # the service list is meant to split
    "${compose[@]}" up -d --no-build ${SERVICES}
fi

# Health as Docker sees it (the compose healthcheck on /healthz), not merely an open port.
wait_healthy() {
    local deadline=$((SECONDS + TIMEOUT)) service container state
    for service in "$@"; do
        container="$("${compose[@]}" ps -q "${service}")"
        [[ -n "${container}" ]] || { log "no container for ${service}"; return 1; }
        while true; do
            state="$(docker inspect --format '{{.State.Status}} {{if .State.Health}}{{.State.Health.Status}}{{end}}' "${container}")"
            case "${state}" in
                "running healthy") log "${service}: healthy"; break ;;
                running*) ;;
                *) log "${service}: ${state} (exit code $(docker inspect --format '{{.State.ExitCode}}' "${container}"))"; return 1 ;;
            esac
            if ((SECONDS > deadline)); then
                log "${service}: not healthy after ${TIMEOUT} s (${state})"
                return 1
            fi
            sleep 2
        done
    done
}
# shellcheck disable=SC2086
wait_healthy ${SERVICES}

# Health and readiness through the published ports, from the host: proves the port mapping and that
# the service listens beyond its container's loopback. /readyz is shown, not judged (503 = degraded).
declare -A published=([inference]=${PORT_BASE} [memory]=$((PORT_BASE + 1)) [trainer]=$((PORT_BASE + 2)))
probe() {
    python3 - "$1" <<'PY'
import sys
import urllib.error
import urllib.request

try:
    with urllib.request.urlopen(sys.argv[1], timeout=10) as response:
        print(response.status, response.read().decode())
except urllib.error.HTTPError as error:
    print(error.code, error.read().decode())
PY
}
for service in ${SERVICES}; do
    url="http://127.0.0.1:${published[${service}]}"
    health="$(probe "${url}/healthz")"
    log "${service}: GET ${url}/healthz -> ${health}"
    [[ "${health}" == 200* ]] || exit 1
    log "${service}: GET ${url}/readyz -> $(probe "${url}/readyz")"
done

if [[ " ${SERVICES} " == *" inference "* ]]; then
    log "POST /v1/act through published port ${PORT_BASE}"
    python3 "${REPO_ROOT}/docker/smoke_act.py" act "http://127.0.0.1:${PORT_BASE}" "${EXPRES_API_KEY}"
    # What was acknowledged must survive a restart of the memory container (its data is a volume).
    memory_url="http://127.0.0.1:${published[memory]}"
    before="$(python3 "${REPO_ROOT}/docker/smoke_act.py" stored "${memory_url}" "${EXPRES_API_KEY}")"
    log "memory holds ${before} experiences; restarting the memory container"
    "${compose[@]}" restart memory
    wait_healthy memory
    after="$(python3 "${REPO_ROOT}/docker/smoke_act.py" stored "${memory_url}" "${EXPRES_API_KEY}")"
    log "memory holds ${after} experiences after the restart"
    [[ "${before}" -ge 1 && "${after}" == "${before}" ]] || { log "experiences lost across the restart"; exit 1; }
    log "OK: ${SERVICES} healthy, /v1/act answered through the published port, outcome stored and kept"
else
    log "OK: ${SERVICES} healthy (inference not started: /v1/act NOT checked)"
fi
