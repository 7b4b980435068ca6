# Scrapes every tier's /metrics: static targets for docker compose, pod discovery on Kubernetes.
# The gateway's /metrics is on its public port, so it needs a bearer token (VPR_GATEWAY_METRICS_TOKEN): its
# jobs read it from a file (compose: the gateway-metrics-token config; Kubernetes: mount the vpr-secrets
# key metrics-token there). The gRPC tiers serve metrics on a port of their own, inside the cluster.
# Alerting rules: alerts.yml beside this file (paths here are relative to this file's folder).
global:
  scrape_interval: 15s
  evaluation_interval: 15s
rule_files: [alerts.yml]
scrape_configs:
  # `tier` labels the targets as the Kubernetes jobs' relabelling does, so that alerts.yml selects by tier
  # (up{tier="shard"}) in both. The gateway job has none: its own vpr_gateway_tier_latency_seconds has a tier
  # label, which a target label would overwrite.
  - job_name: vpr-compose
    static_configs:
      - {targets: ["embedder:9100"], labels: {tier: embedder}}
      - {targets: ["shard-turin:9100", "shard-milan-p0:9100", "shard-milan-p1:9100", "shard-rome:9100"], labels: {tier: shard}}
      - {targets: ["router:9100"], labels: {tier: router}}
  - job_name: vpr-compose-gateway
    authorization: {type: Bearer, credentials_file: /etc/prometheus/gateway-metrics-token}
    static_configs:
      - targets: ["gateway:8080"]
  - job_name: vpr-kubernetes-gateway
    authorization: {type: Bearer, credentials_file: /etc/prometheus/gateway-metrics-token}
    kubernetes_sd_configs: [{role: pod}]
    relabel_configs:
      - {source_labels: [__meta_kubernetes_pod_label_app_kubernetes_io_name], action: keep, regex: gateway}
      - {source_labels: [__meta_kubernetes_pod_annotation_prometheus_io_scrape], action: keep, regex: "true"}
      - source_labels: [__address__, __meta_kubernetes_pod_annotation_prometheus_io_port]
        action: replace
        regex: '([^:]+)(?::\d+)?;(\d+)'
        replacement: '$1:$2'
        target_label: __address__
      # no `tier` target label here: it would overwrite vpr_gateway_tier_latency_seconds's own tier label
  - job_name: vpr-kubernetes-pods
    kubernetes_sd_configs: [{role: pod}]
    relabel_configs:
      - {source_labels: [__meta_kubernetes_pod_annotation_prometheus_io_scrape], action: keep, regex: "true"}
      - {source_labels: [__meta_kubernetes_pod_label_app_kubernetes_io_name], action: drop, regex: gateway}
      - source_labels: [__address__, __meta_kubernetes_pod_annotation_prometheus_io_port]
        action: replace
        regex: '([^:]+)(?::\d+)?;(\d+)'
        replacement: '$1:$2'
        target_label: __address__
      - {source_labels: [__meta_kubernetes_pod_label_app_kubernetes_io_name], target_label: tier}
