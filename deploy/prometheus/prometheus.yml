# Scrapes every tier's /metrics: static targets for docker compose, pod discovery on Kubernetes.
global:
  scrape_interval: 15s
scrape_configs:
  - job_name: vpr-compose
    static_configs:
      - targets: ["embedder:9100", "shard-turin:9100", "shard-milan:9100", "shard-rome:9100", "router:9100", "gateway:8080"]
  - job_name: vpr-kubernetes-pods
    kubernetes_sd_configs: [{role: pod}]
    relabel_configs:
      - {source_labels: [__meta_kubernetes_pod_annotation_prometheus_io_scrape], action: keep, regex: "true"}
      - source_labels: [__address__, __meta_kubernetes_pod_annotation_prometheus_io_port]
        action: replace
        regex: '([^:]+)(?::\d+)?;(\d+)'
        replacement: '$1:$2'
        target_label: __address__
      - {source_labels: [__meta_kubernetes_pod_label_app_kubernetes_io_name], target_label: tier}
