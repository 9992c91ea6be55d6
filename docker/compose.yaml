# One-host Ray cluster + MLflow (PostgreSQL backend) for OccProphet.
#   export RAY_AUTH_TOKEN=$(openssl rand -hex 32) POSTGRES_PASSWORD=$(openssl rand -hex 16)
#   docker compose -f docker/compose.yaml up -d --build [--scale ray-worker=N]
# Published ports bind to 127.0.0.1 (BIND_ADDRESS changes that); Ray token auth is on.
name: occprophet

x-image: &image
  image: occprophet:${OCCPROPHET_TAG:-ray2.60.0-py311-cu128}
  build:
    context: ..
    dockerfile: docker/Dockerfile
    args:
      # CPU host: RAY_TAG=2.60.0-py311-cpu TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
      RAY_TAG: ${RAY_TAG:-2.60.0-py311-cu128}
      TORCH_INDEX_URL: ${TORCH_INDEX_URL:-https://download.pytorch.org/whl/cu128}

x-ray-node: &ray-node
  <<: *image
  # Ray's object store lives in /dev/shm; Docker's 64 MB default makes Ray fall back to /tmp
  # (slow). Size it to ~30% of the host's RAM.
  shm_size: ${RAY_SHM_SIZE:-8gb}
  environment:
    RAY_AUTH_MODE: token
    RAY_AUTH_TOKEN: ${RAY_AUTH_TOKEN:?set RAY_AUTH_TOKEN}
    MLFLOW_TRACKING_URI: http://mlflow:5000
  volumes:
    - shared:/shared
  restart: on-failure

services:
  ray-head:
    <<: *ray-node
    # No GPUs on the head: training workers and trials land on ray-worker.
    command: ["ray", "start", "--head", "--port=6379", "--dashboard-host=0.0.0.0",
              "--num-gpus=0", "--block", "--disable-usage-stats"]
    ports:
      - "${BIND_ADDRESS:-127.0.0.1}:8265:8265"   # dashboard + Ray Jobs API

  ray-worker:
    <<: *ray-node
    # No container_name and no published ports, so `--scale ray-worker=N` can start N copies.
    command: ["ray", "start", "--address=ray-head:6379", "--block"]
    depends_on:
      - ray-head
    deploy:
      resources:
        reservations:
          # Needs the NVIDIA Container Toolkit; delete this block on a CPU-only host.
          # Docker does not spread replicas over GPUs: `count: 1` gives every replica GPU 0 and
          # `count: all` gives every replica all GPUs. On one multi-GPU host keep one worker
          # (all GPUs) or pin device_ids per service; --scale is for CPU workers.
          devices:
            - driver: nvidia
              count: all
              capabilities: [gpu]

  postgres:
    image: postgres:16
    environment:
      POSTGRES_USER: mlflow
      POSTGRES_DB: mlflow
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD}
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U mlflow -d mlflow"]
      interval: 5s
      timeout: 5s
      retries: 12
    restart: unless-stopped

  mlflow:
    <<: *image
    # The password goes into a URI: use URL-safe characters (hex).
    command: ["occprophet", "mlflow-server",
              "--backend-store-uri", "postgresql://mlflow:${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD}@postgres:5432/mlflow",
              "--artifacts-destination", "/shared/mlartifacts",
              "--host", "0.0.0.0", "--port", "5000"]
    environment:
      # MLflow 3 rejects Host headers other than loopback/private IPs; the Ray nodes call it
      # by its service name.
      MLFLOW_SERVER_ALLOWED_HOSTS: "mlflow,mlflow:5000,localhost,localhost:*,127.0.0.1,127.0.0.1:*"
    depends_on:
      postgres:
        condition: service_healthy
    ports:
      - "${BIND_ADDRESS:-127.0.0.1}:5000:5000"
    volumes:
      - shared:/shared
    restart: unless-stopped

volumes:
  shared:   # checkpoints (--storage /shared/ray) and MLflow artifacts (/shared/mlartifacts)
  pgdata:
