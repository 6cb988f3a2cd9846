# The ExpReS stack: memory service, inference service, trainer worker, all from one image.
#
#   docker/build-wheelhouse.sh && docker compose build      # or docker-compose (v1) build
#   EXPRES_API_KEY=change-me docker compose up -d
#   docker compose --profile gpu up -d memory trainer inference-gpu    # GPU inference instead of CPU
#
# Published ports default to 8000 (inference, all interfaces: robots call it), 8001 (memory) and 8002
# (trainer health) on loopback only; EXPRES_*_PUBLISH change them. tests/deploy/test_compose.py checks
# this file against the `expres` commands and the settings classes.
version: "3.9"

x-expres-image: &expres-image
  image: ${EXPRES_IMAGE:-expres-vla:latest}
  build:
    context: .
    dockerfile: docker/Dockerfile
    args:
      BASE_IMAGE: ${EXPRES_BASE_IMAGE:-python:3.11-slim}
      WHEELHOUSE: build/wheelhouse

x-healthcheck-timing: &healthcheck-timing
  interval: 10s
  timeout: 5s
  retries: 5
  start_period: 120s

services:
  memory:
    <<: *expres-image
    command: ["serve", "memory", "--port", "8001"]
    environment:
      EXPRES_HOST: 0.0.0.0
      EXPRES_DATA_DIR: /data
      EXPRES_API_KEY: ${EXPRES_API_KEY:?set EXPRES_API_KEY}
      EXPRES_LOG_LEVEL: ${EXPRES_LOG_LEVEL:-INFO}
    volumes:
      - memory-data:/data          # SQLite, FAISS indexes, jobs and adapters
    ports:
      - "${EXPRES_MEMORY_PUBLISH:-127.0.0.1:8001}:8001"
    healthcheck:
      test: ["CMD", "python3", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8001/healthz', timeout=4)"]
      <<: *healthcheck-timing
    restart: unless-stopped

  inference:
    <<: *expres-image
    command: ["serve", "inference", "--port", "8000"]
    depends_on:
      memory:
        condition: service_healthy
    environment: &inference-environment
      EXPRES_HOST: 0.0.0.0
      EXPRES_DATA_DIR: /data
      EXPRES_MEMORY_URL: http://memory:8001
      EXPRES_API_KEY: ${EXPRES_API_KEY:?set EXPRES_API_KEY}
      EXPRES_LOG_LEVEL: ${EXPRES_LOG_LEVEL:-INFO}
      # Unset: the checkpoint shipped in the image. Another one: put it in the `models` volume (or bind
      # a host directory on /models) and set EXPRES_CHECKPOINT=/models/<name>.
      EXPRES_CHECKPOINT:
    volumes:
      - models:/models:ro
      - inference-data:/data
    ports:
      - "${EXPRES_INFERENCE_PUBLISH:-8000}:8000"
    healthcheck:
      test: ["CMD", "python3", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4)"]
      <<: *healthcheck-timing
    restart: unless-stopped

  # The same service on a GPU: its own image, built from a wheelhouse holding a CUDA build of torch
  # (README "Docker deployment"); needs the NVIDIA container toolkit. Publishes on 8010 so it can run
  # beside the CPU one; `docker compose --profile gpu up -d memory trainer inference-gpu` runs it alone.
  inference-gpu:
    <<: *expres-image
    image: ${EXPRES_GPU_IMAGE:-expres-vla:gpu}
    build:
      context: .
      dockerfile: docker/Dockerfile
      args:
        BASE_IMAGE: ${EXPRES_BASE_IMAGE:-python:3.11-slim}
        WHEELHOUSE: build/wheelhouse-gpu
    profiles: [gpu]
    command: ["serve", "inference", "--port", "8000"]
    depends_on:
      memory:
        condition: service_healthy
    environment:
      <<: *inference-environment
      EXPRES_DEVICE: cuda
    volumes:
      - models:/models:ro
      - inference-gpu-data:/data
    ports:
      - "${EXPRES_INFERENCE_GPU_PUBLISH:-8010}:8000"
    healthcheck:
      test: ["CMD", "python3", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4)"]
      <<: *healthcheck-timing
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
    restart: unless-stopped

  trainer:
    <<: *expres-image
    command: ["serve", "trainer", "--port", "8002"]
    depends_on:
      memory:
        condition: service_healthy
    environment:
      EXPRES_HOST: 0.0.0.0
      EXPRES_DATA_DIR: /data
      EXPRES_MEMORY_URL: http://memory:8001
      EXPRES_API_KEY: ${EXPRES_API_KEY:?set EXPRES_API_KEY}
      EXPRES_LOG_LEVEL: ${EXPRES_LOG_LEVEL:-INFO}
      EXPRES_CHECKPOINT:
    volumes:
      - models:/models:ro
      - trainer-data:/data         # scratch space of running jobs; results go to the memory service
    ports:
      - "${EXPRES_TRAINER_PUBLISH:-127.0.0.1:8002}:8002"
    healthcheck:
      test: ["CMD", "python3", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8002/healthz', timeout=4)"]
      <<: *healthcheck-timing
    restart: unless-stopped

volumes:
  memory-data:
  models:
  inference-data:
  inference-gpu-data:
  trainer-data:
