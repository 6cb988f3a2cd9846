# The ExpReS stack: memory service, inference service, trainer worker, all from one image.
#
#   docker/build-wheelhouse.sh && docker compose build      # or docker-compose (v1) build
#   EXPRES_API_KEY=... EXPRES_INFERENCE_KEY=... EXPRES_TRAINER_KEY=... docker compose up -d
#   (the admin key, and the keys of the `service` role the inference service and the trainers send to the
#   memory, which holds them from EXPRES_SERVICE_KEYS; robots and operators get keys from `expres keys
#   create`: docs/security.md)
#   docker compose --profile gpu up -d memory trainer inference-gpu    # GPU inference instead of CPU
#
# A fleet on one PostgreSQL (docs/fleet.md): two memory replicas, two inference replicas, two trainers.
#   (the same keys and EXPRES_POSTGRES_PASSWORD) docker compose --profile fleet up -d \
#     postgres memory-1 memory-2 inference-1 inference-2 trainer-1 trainer-2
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

# The fleet profile's memory: PostgreSQL (the same image's psycopg) and the adapter files on one volume
# that both memory replicas mount, as the registry's rows are in the shared database.
# Compose interpolates every service whatever the profile, so the password cannot be `:?`-required here
# (the default profile would refuse to start without it): the postgres container refuses an empty one.
x-fleet-database-url: &fleet-database-url postgresql+psycopg://expres:${EXPRES_POSTGRES_PASSWORD:-}@postgres:5432/expres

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
      EXPRES_AUTH_KEYS: "true"
      EXPRES_SERVICE_KEYS: '{"inference": "${EXPRES_INFERENCE_KEY:?set EXPRES_INFERENCE_KEY}", "trainer": "${EXPRES_TRAINER_KEY:?set EXPRES_TRAINER_KEY}"}'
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
      EXPRES_AUTH_KEYS: "true"
      EXPRES_MEMORY_API_KEY: ${EXPRES_INFERENCE_KEY:?set EXPRES_INFERENCE_KEY}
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
  # (docs/deployment.md); needs the NVIDIA container toolkit. Publishes on 8010 so it can run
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
      EXPRES_AUTH_KEYS: "true"
      EXPRES_MEMORY_API_KEY: ${EXPRES_TRAINER_KEY:?set EXPRES_TRAINER_KEY}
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

  # ---- the fleet profile: PostgreSQL + 2 memory + 2 inference + 2 trainer replicas ---------------------
  # Debian's PostgreSQL 15 in the project's own base image (no registry needed): docker/postgres.Dockerfile.
  postgres:
    image: ${EXPRES_POSTGRES_IMAGE:-expres-postgres:15}
    build:
      context: .
      dockerfile: docker/postgres.Dockerfile
      args:
        BASE_IMAGE: ${EXPRES_BASE_IMAGE:-python:3.11-slim}
    profiles: [fleet]
    environment:
      POSTGRES_USER: expres
      POSTGRES_DB: expres
      POSTGRES_PASSWORD: ${EXPRES_POSTGRES_PASSWORD:-}
    volumes:
      - postgres-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD", "pg_isready", "-h", "127.0.0.1", "-U", "expres", "-d", "expres"]
      interval: 5s
      timeout: 5s
      retries: 10
      start_period: 30s
    restart: unless-stopped

  memory-1: &fleet-memory
    <<: *expres-image
    profiles: [fleet]
    command: ["serve", "memory", "--port", "8001"]
    depends_on:
      postgres:
        condition: service_healthy
    environment:
      EXPRES_HOST: 0.0.0.0
      EXPRES_DATA_DIR: /data
      EXPRES_DATABASE_URL: *fleet-database-url
      EXPRES_API_KEY: ${EXPRES_API_KEY:?set EXPRES_API_KEY}
      EXPRES_AUTH_KEYS: "true"
      EXPRES_SERVICE_KEYS: '{"inference": "${EXPRES_INFERENCE_KEY:?set EXPRES_INFERENCE_KEY}", "trainer": "${EXPRES_TRAINER_KEY:?set EXPRES_TRAINER_KEY}"}'
      EXPRES_LOG_LEVEL: ${EXPRES_LOG_LEVEL:-INFO}
    volumes:
      - fleet-memory-data:/data    # adapter files, shared by both replicas
    ports:
      - "${EXPRES_MEMORY_1_PUBLISH:-127.0.0.1:8111}:8001"
    healthcheck:
      test: ["CMD", "python3", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8001/healthz', timeout=4)"]
      <<: *healthcheck-timing
    restart: unless-stopped

  memory-2:
    <<: *fleet-memory
    ports:
      - "${EXPRES_MEMORY_2_PUBLISH:-127.0.0.1:8112}:8001"

  inference-1: &fleet-inference
    <<: *expres-image
    profiles: [fleet]
    command: ["serve", "inference", "--port", "8000"]
    depends_on:
      memory-1:
        condition: service_healthy
      memory-2:
        condition: service_healthy
    environment: &fleet-inference-environment
      EXPRES_HOST: 0.0.0.0
      EXPRES_DATA_DIR: /data
      # Both replicas: the SDK fails over to the other one (reads, and writes that were never sent).
      EXPRES_MEMORY_URL: http://memory-1:8001,http://memory-2:8001
      EXPRES_API_KEY: ${EXPRES_API_KEY:?set EXPRES_API_KEY}
      EXPRES_AUTH_KEYS: "true"
      EXPRES_MEMORY_API_KEY: ${EXPRES_INFERENCE_KEY:?set EXPRES_INFERENCE_KEY}
      EXPRES_LOG_LEVEL: ${EXPRES_LOG_LEVEL:-INFO}
      EXPRES_CHECKPOINT:
    volumes:
      - models:/models:ro
      - fleet-inference-1-data:/data
    ports:
      - "${EXPRES_INFERENCE_1_PUBLISH:-8100}:8000"
    healthcheck:
      test: ["CMD", "python3", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4)"]
      <<: *healthcheck-timing
    restart: unless-stopped

  inference-2:
    <<: *fleet-inference
    environment:
      <<: *fleet-inference-environment
      # The other replica first: each inference replica has its own preferred memory replica.
      EXPRES_MEMORY_URL: http://memory-2:8001,http://memory-1:8001
    volumes:
      - models:/models:ro
      - fleet-inference-2-data:/data
    ports:
      - "${EXPRES_INFERENCE_2_PUBLISH:-8101}:8000"

  trainer-1: &fleet-trainer
    <<: *expres-image
    profiles: [fleet]
    command: ["serve", "trainer", "--port", "8002"]
    depends_on:
      memory-1:
        condition: service_healthy
      memory-2:
        condition: service_healthy
    environment: &fleet-trainer-environment
      EXPRES_HOST: 0.0.0.0
      EXPRES_DATA_DIR: /data
      EXPRES_MEMORY_URL: http://memory-1:8001,http://memory-2:8001
      EXPRES_API_KEY: ${EXPRES_API_KEY:?set EXPRES_API_KEY}
      EXPRES_AUTH_KEYS: "true"
      EXPRES_MEMORY_API_KEY: ${EXPRES_TRAINER_KEY:?set EXPRES_TRAINER_KEY}
      EXPRES_LOG_LEVEL: ${EXPRES_LOG_LEVEL:-INFO}
      EXPRES_CHECKPOINT:
    volumes:
      - models:/models:ro
      - fleet-trainer-1-data:/data
    ports:
      - "${EXPRES_TRAINER_1_PUBLISH:-127.0.0.1:8121}:8002"
    healthcheck:
      test: ["CMD", "python3", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8002/healthz', timeout=4)"]
      <<: *healthcheck-timing
    restart: unless-stopped

  trainer-2:
    <<: *fleet-trainer
    environment:
      <<: *fleet-trainer-environment
      EXPRES_MEMORY_URL: http://memory-2:8001,http://memory-1:8001
    volumes:
      - models:/models:ro
      - fleet-trainer-2-data:/data
    ports:
      - "${EXPRES_TRAINER_2_PUBLISH:-127.0.0.1:8122}:8002"

volumes:
  memory-data:
  models:
  inference-data:
  inference-gpu-data:
  trainer-data:
  postgres-data:
  fleet-memory-data:
  fleet-inference-1-data:
  fleet-inference-2-data:
  fleet-trainer-1-data:
  fleet-trainer-2-data:
