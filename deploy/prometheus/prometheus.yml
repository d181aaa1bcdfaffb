# Prometheus scrape config for a microswim instance reached at a fixed address
# (local run, `podman run -p 127.0.0.1:8080:8080 ...`, or a VM).
# For Kubernetes use prometheus-kubernetes.yml (pod discovery by annotations); both set
# job="microswim", which the alert rules in alerts.yml select on.
#
#   promtool check config deploy/prometheus/prometheus.yml
#   prometheus --config.file=deploy/prometheus/prometheus.yml --web.listen-address=127.0.0.1:9090
global:
  scrape_interval: 15s
  scrape_timeout: 5s
  evaluation_interval: 15s
  external_labels:
    service: microswim

rule_files:
  - alerts.yml

# Point this at your Alertmanager; without it alerts are only visible at /alerts.
# alerting:
#   alertmanagers:
#     - static_configs:
#         - targets: ["127.0.0.1:9093"]

scrape_configs:
  - job_name: microswim
    metrics_path: /metrics
    scheme: http
    static_configs:
      # The metrics_listen address (GET /metrics, open); /metrics on the main port needs an
      # admin key while authentication is on.
      - targets: ["127.0.0.1:9090"]
        labels:
          env: local
