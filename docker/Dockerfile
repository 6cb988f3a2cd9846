# One image for the whole stack; the command picks the service (`serve memory|inference|trainer`).
#
#   docker/build-wheelhouse.sh                        # wheels on the host -> build/wheelhouse
#   docker build -f docker/Dockerfile -t expres-vla:latest .
#   docker build -f docker/Dockerfile --build-arg BASE_IMAGE=expres-base:bookworm -t expres-vla:latest .
#
# The build installs only from the wheelhouse (`--no-index`), so it needs no network. BASE_IMAGE must
# carry the Python minor version the wheelhouse was built for (3.11).
ARG BASE_IMAGE=python:3.11-slim

FROM ${BASE_IMAGE} AS builder
# Where build-wheelhouse.sh put the wheels, relative to the context: a second wheelhouse holding a CUDA
# build of torch gives the GPU image (see docker-compose.yml, service inference-gpu).
ARG WHEELHOUSE=build/wheelhouse
ENV PIP_NO_INDEX=1 \
    PIP_FIND_LINKS=/wheels \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1
COPY ${WHEELHOUSE} /wheels
RUN python3 -m venv /opt/expres
# The project last, so that a code change reuses the layers above. README.m[d]: pyproject.toml names the
# README, and the glob keeps the build working in a tree that does not have one yet.
COPY pyproject.toml README.m[d] /src/
COPY schemas /src/schemas
COPY services /src/services
COPY clients /src/clients
# Non-editable install; build isolation takes the build backend (hatchling) from the wheelhouse too. Files keep
# their mode from the source tree: make everything readable by the non-root runtime user.
RUN /opt/expres/bin/pip install "/src[client,server,sim,postgres]" \
    && chmod -R a+rX /opt/expres \
    && /opt/expres/bin/expres --help >/dev/null \
    && if [ -d /src/services/src/expres/services/policy/checkpoints/default ]; then \
        installed="$(/opt/expres/bin/python -c 'from expres.services.policy.checkpoint import default_checkpoint_dir as d; print(d())')" \
        && (cd /src/services/src/expres/services/policy/checkpoints/default && find . -type f ! -name '*.pyc' ! -path '*/__pycache__/*') \
            | while read -r file; do \
                cmp "/src/services/src/expres/services/policy/checkpoints/default/${file}" "${installed}/${file}" \
                || { echo "shipped checkpoint file ${file} is not installed in ${installed}" >&2; exit 1; }; \
            done; \
    fi

FROM ${BASE_IMAGE} AS runtime
# Headless EGL/Mesa for MuJoCo. expres-base (docker/build-base-image.sh) already has them; on an ordinary
# Debian base such as python:3.11-slim they come from apt.
RUN if ! ldconfig -p | grep -q 'libEGL_mesa.so.0'; then \
        apt-get update \
        && apt-get install -y --no-install-recommends libegl1 libgl1 libgles2 libopengl0 libegl-mesa0 libgl1-mesa-dri \
        && rm -rf /var/lib/apt/lists/*; \
    fi \
    && useradd --system --uid 10001 --user-group --create-home --home-dir /home/expres --shell /usr/sbin/nologin expres \
    && mkdir -p /data /models \
    && chown expres:expres /data /models
# The data directory and the model directory are volumes in docker-compose.yml; a named volume starts
# as a copy of these (empty, owned by expres) directories, so the non-root user can write to it.
# No network at run time: the Hugging Face libraries must never try to download anything.
ENV PATH=/opt/expres/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    EXPRES_HOST=0.0.0.0 \
    EXPRES_DATA_DIR=/data \
    MUJOCO_GL=egl \
    PYOPENGL_PLATFORM=egl \
    HF_HUB_OFFLINE=1 \
    TRANSFORMERS_OFFLINE=1
USER expres
WORKDIR /home/expres
VOLUME ["/data"]
EXPOSE 8000 8001 8002
ENTRYPOINT ["expres"]
CMD ["--help"]
# Last, so the 2 GB environment is the only layer written after the base (copy-on-write storage
# drivers such as vfs copy the whole file system once per layer).
COPY --from=builder /opt/expres /opt/expres
