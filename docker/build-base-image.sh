#!/usr/bin/env bash
# Build a Debian base image from Debian's own packages with debootstrap and `docker import` it.
#
# For machines that reach a Debian mirror but no image registry. Everyone else builds on the default
# `python:3.11-slim` and never needs this. The result carries the same Python minor version as the
# host (bookworm -> 3.11) so wheels built on the host by build-wheelhouse.sh install unchanged, plus the
# EGL/Mesa libraries MuJoCo needs to render headless.
#
#   docker/build-base-image.sh                      # -> expres-base:bookworm
#   docker build --build-arg BASE_IMAGE=expres-base:bookworm -f docker/Dockerfile .
#
# Environment: SUITE (bookworm), MIRROR (http://deb.debian.org/debian), IMAGE (expres-base:$SUITE),
# WORK_DIR (build/base-image). Needs root, debootstrap and a running Docker engine.
set -euo pipefail

SUITE="${SUITE:-bookworm}"
MIRROR="${MIRROR:-http://deb.debian.org/debian}"
IMAGE="${IMAGE:-expres-base:${SUITE}}"
REPO_ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
WORK_DIR="${WORK_DIR:-${REPO_ROOT}/build/base-image}"
ROOTFS="${WORK_DIR}/rootfs-${SUITE}"

PACKAGES=(
    ca-certificates
    python3 python3-venv
    # Headless rendering for MuJoCo (MUJOCO_GL=egl): GLVND dispatch plus Mesa's software EGL driver.
    libegl1 libgl1 libgles2 libopengl0 libegl-mesa0 libgl1-mesa-dri
)

if [[ "$(id -u)" != 0 ]]; then
    echo "build-base-image.sh: debootstrap needs root" >&2
    exit 1
fi
command -v debootstrap >/dev/null || { echo "build-base-image.sh: apt-get install debootstrap" >&2; exit 1; }

rm -rf "${ROOTFS}"
mkdir -p "${WORK_DIR}"
echo "==> debootstrap ${SUITE} from ${MIRROR} into ${ROOTFS}"
debootstrap --variant=minbase --include="$(IFS=,; echo "${PACKAGES[*]}")" "${SUITE}" "${ROOTFS}" "${MIRROR}"

# Nothing in the image needs the package caches or docs; they are a third of a minbase root.
rm -rf "${ROOTFS}"/var/cache/apt/archives/*.deb "${ROOTFS}"/var/lib/apt/lists/* \
    "${ROOTFS}"/usr/share/doc/* "${ROOTFS}"/usr/share/man/* "${ROOTFS}"/usr/share/info/*
python_version="$(chroot "${ROOTFS}" python3 -c 'import sys; print("%d.%d" % sys.version_info[:2])')"
echo "==> python3 in the image: ${python_version}"

echo "==> docker import as ${IMAGE}"
tar --numeric-owner -C "${ROOTFS}" -c . | docker import \
    --change 'ENV LANG=C.UTF-8' \
    --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
    --change 'CMD ["python3"]' \
    --message "debootstrap ${SUITE} minbase + python3 + EGL/Mesa (docker/build-base-image.sh)" \
    - "${IMAGE}"
rm -rf "${ROOTFS}"
docker image ls "${IMAGE}"
