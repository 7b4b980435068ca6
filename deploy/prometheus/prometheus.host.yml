# prometheus.yml's compose jobs for deploy/docker-compose.host.yml, where every tier listens on 127.0.0.1
# with a port of its own (that file lists them); the same job names and tier labels, so alerts.yml applies.
global:
  scrape_interval: 5s
  evaluation_interval: 5s
rule_files: [alerts.yml]
scrape_configs:
  - job_name: vpr-compose
    static_configs:
      - {targets: ["127.0.0.1:26101"], labels: {tier: embedder}}
      - {targets: ["127.0.0.1:26102", "127.0.0.1:26103", "127.0.0.1:26104", "127.0.0.1:26105"], labels: {tier: shard}}
      - {targets: ["127.0.0.1:26106"], labels: {tier: router}}
  - job_name: vpr-compose-gateway
    authorization: {type: Bearer, credentials_file: /etc/prometheus/gateway-metrics-token}
    static_configs:
      - targets: ["127.0.0.1:26080"]
