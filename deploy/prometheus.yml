# Prometheus for docker compose: every refiner replica (found by DNS, so `--scale` needs no
# edit here) and Envoy's own statistics (retries, health-check results, per-replica traffic).
global:
  scrape_interval: 5s
  evaluation_interval: 15s

scrape_configs:
  - job_name: gmflow-refiner
    # Compose's DNS answers the service name with one A record per replica; each becomes a
    # target, labelled instance="<replica ip>:9090".
    dns_sd_configs:
      - names: [refiner]
        type: A
        port: 9090
        refresh_interval: 10s

  - job_name: envoy
    metrics_path: /stats/prometheus
    static_configs:
      - targets: ["envoy:9901"]
