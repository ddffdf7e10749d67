# Prometheus scrape config: the mmgail learner's /metrics (default port 9400) and, where the
# nodes run `ray start --metrics-export-port=8080`, Ray's own metrics.
global:
  scrape_interval: 5s
  evaluation_interval: 15s
rule_files:
  - alerts.yml
scrape_configs:
  - job_name: mmgail-learner
    metrics_path: /metrics
    static_configs:
      - targets: ["127.0.0.1:9400"]
  - job_name: ray
    metrics_path: /metrics
    static_configs:
      - targets: ["127.0.0.1:8080"]
