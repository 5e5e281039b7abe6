# Kiln on one Docker host: the API (with its dispatcher), a Ray cluster (a head and scalable
# workers; GPU workers with `--profile gpu`), MinIO as the artifact store, PostgreSQL as the job
# database, Prometheus and Grafana. deploy/README.md walks from `docker compose up` to a
# finished job. Settings come from .env (`cp .env.example .env`).
#
#   docker compose up -d --build
#   docker compose up -d --scale ray-worker=3                  # more CPU workers
#   docker compose --profile gpu up -d --scale ray-worker-gpu=2 # NVIDIA GPU workers

name: kiln

x-kiln-image: &kiln-build
  context: .
  dockerfile: deploy/Dockerfile

# What every Kiln process reads to reach the artifact store: the API and its job drivers,
# and the stage tasks on every Ray node (workers/artifact_store.py, boto3's AWS_* variables).
x-s3-env: &s3-env
  KILN_S3_ENDPOINT_URL: http://minio:9000
  AWS_ACCESS_KEY_ID: ${MINIO_ROOT_USER:?set MINIO_ROOT_USER in .env}
  AWS_SECRET_ACCESS_KEY: ${MINIO_ROOT_PASSWORD:?set MINIO_ROOT_PASSWORD in .env}
  AWS_DEFAULT_REGION: us-east-1

# Ray (2.61 on) authenticates every connection to a cluster with one shared token: the API's
# Jobs API client and every Ray node hold the same one.
x-ray-token: &ray-token
  RAY_AUTH_TOKEN: ${RAY_AUTH_TOKEN:?set RAY_AUTH_TOKEN in .env}

x-ray-node: &ray-node
  image: kiln-worker:latest
  build:
    <<: *kiln-build
    target: worker
  shm_size: ${RAY_SHM_SIZE:-2gb}
  restart: unless-stopped
  environment:
    <<: [*s3-env, *ray-token]
    RAY_HEAD_ADDRESS: ray-head:6379
    # Prometheus scrapes the nodes' metrics without the token (they stay on the stack's network).
    RAY_AUTH_SKIP_METRICS: "1"
  healthcheck:
    # The raylet's health, as the node's dashboard agent reports it (KubeRay probes the same).
    test: ["CMD-SHELL", "wget -q -O- http://127.0.0.1:52365/api/local_raylet_healthz | grep -q success"]
    interval: 15s
    timeout: 5s
    retries: 4
    start_period: 30s

services:
  api:
    image: kiln-api:latest
    build:
      <<: *kiln-build
      target: api
    command: ["kiln", "serve", "--host", "0.0.0.0", "--port", "8000"]
    restart: unless-stopped
    environment:
      <<: [*s3-env, *ray-token]
      KILN_ENVIRONMENT: production
      # yamllint disable-line rule:line-length
      KILN_DATABASE_URL: postgresql+psycopg://${POSTGRES_USER:-kiln}:${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in .env}@postgres:5432/${POSTGRES_DB:-kiln}
      KILN_STORE_URL: s3://${S3_BUCKET:-kiln}
      # Cluster mode: each job's driver is a Ray job on the cluster (submitted to the head's
      # Jobs API), so restarting this container does not stop a job.
      KILN_RAY_JOBS_ADDRESS: http://ray-head:8265
      KILN_VIEWER_SECRET: ${KILN_VIEWER_SECRET:?set KILN_VIEWER_SECRET in .env}
      KILN_MAX_CONCURRENT_JOBS: ${KILN_MAX_CONCURRENT_JOBS:-2}
      KILN_DATA_DIR: /var/lib/kiln
    ports:
      - "${BIND_ADDRESS:-127.0.0.1}:${API_PORT:-8000}:8000"
    volumes:
      - api-data:/var/lib/kiln
    healthcheck:
      test: ["CMD-SHELL", "wget -q -O /dev/null http://127.0.0.1:8000/healthz"]
      interval: 15s
      timeout: 5s
      retries: 4
      start_period: 30s
    depends_on:
      postgres:
        condition: service_healthy
      minio-init:
        condition: service_completed_successfully
      ray-head:
        condition: service_healthy

  ray-head:
    <<: *ray-node
    command:
      - bash
      - -c
      - >-
        exec ray start --head --block --port=6379 --ray-client-server-port=10001
        --dashboard-host=0.0.0.0 --dashboard-port=8265 --metrics-export-port=8080
        --dashboard-agent-listen-port=52365 --num-cpus=${RAY_HEAD_NUM_CPUS:-0}
        --disable-usage-stats
    ports:
      - "${BIND_ADDRESS:-127.0.0.1}:${RAY_DASHBOARD_PORT:-8265}:8265"
    volumes:
      # Ray writes prom_metrics_service_discovery.json here; Prometheus reads it.
      - ray-head-tmp:/tmp/ray
    healthcheck:
      test: ["CMD-SHELL", "wget -q -O- http://127.0.0.1:8265/api/gcs_healthz | grep -q success"]
      interval: 15s
      timeout: 5s
      retries: 4
      start_period: 30s

  ray-worker:
    <<: *ray-node
    command:
      - bash
      - -c
      - >-
        exec ray start --block --address=ray-head:6379 --metrics-export-port=8080
        --dashboard-agent-listen-port=52365 --disable-usage-stats
    depends_on:
      ray-head:
        condition: service_healthy

  ray-worker-gpu:
    <<: *ray-node
    image: kiln-worker-cuda:latest
    build:
      <<: *kiln-build
      target: worker-cuda
    profiles: ["gpu"]
    command:
      - bash
      - -c
      - >-
        exec ray start --block --address=ray-head:6379 --metrics-export-port=8080
        --dashboard-agent-listen-port=52365 --disable-usage-stats
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: all
              capabilities: [gpu]
    depends_on:
      ray-head:
        condition: service_healthy

  minio:
    image: quay.io/minio/minio:RELEASE.2025-04-22T22-12-26Z
    command: ["server", "/data", "--console-address", ":9001"]
    restart: unless-stopped
    environment:
      MINIO_ROOT_USER: ${MINIO_ROOT_USER:?set MINIO_ROOT_USER in .env}
      MINIO_ROOT_PASSWORD: ${MINIO_ROOT_PASSWORD:?set MINIO_ROOT_PASSWORD in .env}
    ports:
      - "${BIND_ADDRESS:-127.0.0.1}:${MINIO_CONSOLE_PORT:-9001}:9001"
    volumes:
      - minio-data:/data
    healthcheck:
      test: ["CMD", "mc", "ready", "local"]
      interval: 10s
      timeout: 5s
      retries: 6
      start_period: 10s

  # One-shot: creates the bucket, then exits 0 (the API waits for that).
  minio-init:
    image: quay.io/minio/mc:RELEASE.2025-04-16T18-13-26Z
    restart: "no"
    environment:
      MINIO_ROOT_USER: ${MINIO_ROOT_USER:?set MINIO_ROOT_USER in .env}
      MINIO_ROOT_PASSWORD: ${MINIO_ROOT_PASSWORD:?set MINIO_ROOT_PASSWORD in .env}
      S3_BUCKET: ${S3_BUCKET:-kiln}
    entrypoint:
      - /bin/sh
      - -ec
      - >-
        mc alias set kiln http://minio:9000 "$$MINIO_ROOT_USER" "$$MINIO_ROOT_PASSWORD" &&
        mc mb --ignore-existing "kiln/$$S3_BUCKET"
    depends_on:
      minio:
        condition: service_healthy

  postgres:
    image: postgres:17-alpine
    restart: unless-stopped
    environment:
      POSTGRES_USER: ${POSTGRES_USER:-kiln}
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in .env}
      POSTGRES_DB: ${POSTGRES_DB:-kiln}
    volumes:
      - postgres-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U \"$$POSTGRES_USER\" -d \"$$POSTGRES_DB\""]
      interval: 10s
      timeout: 5s
      retries: 6
      start_period: 10s

  prometheus:
    image: prom/prometheus:v3.5.0
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.path=/prometheus
      - --storage.tsdb.retention.time=30d
    restart: unless-stopped
    ports:
      - "${BIND_ADDRESS:-127.0.0.1}:${PROMETHEUS_PORT:-9090}:9090"
    volumes:
      - ./deploy/prometheus/prometheus.yml:/etc/prometheus/prometheus.yml:ro
      - ray-head-tmp:/tmp/ray:ro
      - prometheus-data:/prometheus
    healthcheck:
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:9090/-/ready"]
      interval: 15s
      timeout: 5s
      retries: 4
      start_period: 10s
    depends_on:
      ray-head:
        condition: service_healthy

  grafana:
    image: grafana/grafana:12.1.1
    restart: unless-stopped
    environment:
      GF_SECURITY_ADMIN_USER: ${GRAFANA_ADMIN_USER:-admin}
      GF_SECURITY_ADMIN_PASSWORD: ${GRAFANA_ADMIN_PASSWORD:?set GRAFANA_ADMIN_PASSWORD in .env}
      GF_USERS_ALLOW_SIGN_UP: "false"
      GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH: /etc/grafana/dashboards/kiln.json
    ports:
      - "${BIND_ADDRESS:-127.0.0.1}:${GRAFANA_PORT:-3000}:3000"
    volumes:
      - ./deploy/grafana/provisioning:/etc/grafana/provisioning:ro
      - ./deploy/grafana/dashboards:/etc/grafana/dashboards:ro
      - grafana-data:/var/lib/grafana
    healthcheck:
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:3000/api/health"]
      interval: 15s
      timeout: 5s
      retries: 4
      start_period: 20s
    depends_on:
      prometheus:
        condition: service_healthy

volumes:
  api-data:
  ray-head-tmp:
  minio-data:
  postgres-data:
  prometheus-data:
  grafana-data:
