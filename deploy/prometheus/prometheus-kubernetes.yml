# Prometheus scrape config for microswim on Kubernetes. Discovers pods in namespace "microswim"
# that carry the annotations set in deploy/k8s/deployment.yaml:
#   prometheus.io/scrape: "true", prometheus.io/port: "9090" (metrics_listen), prometheus.io/path: /metrics
# Needs RBAC for Prometheus to list/watch pods in that namespace.
#
#   promtool check config deploy/prometheus/prometheus-kubernetes.yml
global:
  scrape_interval: 15s
  scrape_timeout: 5s
  evaluation_interval: 15s
  external_labels:
    service: microswim

rule_files:
  - alerts.yml

scrape_configs:
  - job_name: microswim
    kubernetes_sd_configs:
      - role: pod
        namespaces:
          names: [microswim]
    relabel_configs:
      - source_labels: [__meta_kubernetes_pod_annotation_prometheus_io_scrape]
        action: keep
        regex: "true"
      - source_labels: [__meta_kubernetes_pod_label_app_kubernetes_io_name]
        action: keep
        regex: microswim
      - source_labels: [__meta_kubernetes_pod_annotation_prometheus_io_path]
        action: replace
        target_label: __metrics_path__
        regex: (.+)
      - source_labels: [__address__, __meta_kubernetes_pod_annotation_prometheus_io_port]
        action: replace
        regex: ([^:]+)(?::\d+)?;(\d+)
        replacement: $1:$2
        target_label: __address__
      - source_labels: [__meta_kubernetes_namespace]
        target_label: namespace
      - source_labels: [__meta_kubernetes_pod_name]
        target_label: pod
