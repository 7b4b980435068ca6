# Alerting rules for the cluster, loaded through prometheus.yml's rule_files (compose mounts this file beside
# it; on Kubernetes ship both files in the Prometheus config). Every metric named here is one the code exports
# (tests/deploy/test_deploy.py holds that); alerts_test.yml unit-tests each rule with `promtool test rules`,
# and tests/deploy/test_prometheus.py fires "shard down" in a real Prometheus against a real cluster.
groups:
  - name: vpr
    rules:
      # The scrape target itself: a shard process that is gone, or too stuck to serve /metrics, is down.
      # `tier` is a target label (compose: static_configs labels; Kubernetes: the pod's app name).
      - alert: VprShardDown
        expr: up{tier="shard"} == 0
        for: 1m
        labels: {severity: page}
        annotations:
          summary: "shard {{ $labels.instance }} is down"
          description: "Prometheus cannot scrape this shard; its city is answered only by other replicas, or not at all."

      # Coverage is the share of router searches that every selected city answered. Below 1, some answers are
      # partial: a city had no replica that answered in time (the router says so in each answer's coverage).
      - alert: VprCoverageBelowOne
        expr: |
          1 - sum(rate(vpr_router_partial_results_total[5m]))
            / sum(rate(vpr_rpc_requests_total{tier="router", method=~"Search|SearchFrame"}[5m]))
          < 1
        for: 5m
        labels: {severity: page}
        annotations:
          summary: "search coverage is {{ $value | humanizePercentage }}"
          description: "Some searches are answered without every city they asked for."

      # What users wait for: the gateway's search endpoint, end to end.
      - alert: VprSearchLatencyP99High
        expr: |
          histogram_quantile(0.99,
            sum by (le) (rate(vpr_gateway_request_latency_seconds_bucket{route="/api/v1/search"}[5m])))
          > 2
        for: 10m
        labels: {severity: ticket}
        annotations:
          summary: "search p99 is {{ $value | humanizeDuration }} (threshold 2s)"

      # An embedder refuses images (RESOURCE_EXHAUSTED with a retry hint) only when its queue is full.
      - alert: VprEmbedderQueueFull
        expr: sum by (instance) (rate(vpr_embedder_images_rejected_total[5m])) > 0
        for: 2m
        labels: {severity: ticket}
        annotations:
          summary: "embedder {{ $labels.instance }} is refusing images: its queue is full"
          description: "Add embedder replicas, or raise max_queue if the machine has CPU to spare."
