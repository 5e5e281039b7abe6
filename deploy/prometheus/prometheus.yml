# Prometheus for the docker-compose stack (docker-compose.yml mounts it read-only).
global:
  scrape_interval: 15s
  evaluation_interval: 15s

scrape_configs:
  # The API's /metrics (services/metrics.py). Every replica of the `api` service, found
  # through Docker's DNS (`docker compose up --scale api=2` adds targets by itself).
  - job_name: kiln-api
    metrics_path: /metrics
    dns_sd_configs:
      - names: [api]
        type: A
        port: 8000
        refresh_interval: 30s

  # Ray's metrics: every node's metrics agent (--metrics-export-port=8080). The head lists
  # the alive nodes in this file (Ray's documented service discovery for Prometheus; recent
  # Ray writes it in the session folder and links it here). The ray-head-tmp volume is mounted
  # at the same path as in the head, so the link resolves and scaled workers are found.
  - job_name: ray
    file_sd_configs:
      - files: [/tmp/ray/prom_metrics_service_discovery.json]
        refresh_interval: 30s
