# Unit tests of alerts.yml: `promtool test rules deploy/prometheus/alerts_test.yml` (tests/deploy/test_prometheus.py
# runs it). Samples every 15s, as prometheus.yml scrapes; each rule is shown silent while things are well and
# firing, after its real `for:`, once they are not.
rule_files: [alerts.yml]
evaluation_interval: 15s

tests:
  - name: a shard unscraped for its whole `for:` (1m) pages; a healthy shard and a down router do not
    interval: 15s
    input_series:
      - series: 'up{job="vpr-compose", instance="shard-milan-p0:9100", tier="shard"}'
        values: "1 1 0 0 0 0 0 0 0 0"  # down from 30s
      - series: 'up{job="vpr-compose", instance="shard-turin:9100", tier="shard"}'
        values: "1x9"
      - series: 'up{job="vpr-compose", instance="router:9100", tier="router"}'
        values: "0x9"
    alert_rule_test:
      - {eval_time: 15s, alertname: VprShardDown, exp_alerts: []}
      - {eval_time: 75s, alertname: VprShardDown, exp_alerts: []}  # down for 45s: pending, not firing
      - eval_time: 90s
        alertname: VprShardDown
        exp_alerts:
          - exp_labels: {severity: page, job: vpr-compose, instance: "shard-milan-p0:9100", tier: shard}
            exp_annotations:
              summary: "shard shard-milan-p0:9100 is down"
              description: "Prometheus cannot scrape this shard; its city is answered only by other replicas, or not at all."

  - name: partial answers for 5m page with the coverage; full coverage or no searches do not
    interval: 15s
    input_series:
      # 4 router searches a second throughout; from 5m on, one a second is partial (coverage 0.75)
      - series: 'vpr_rpc_requests_total{tier="router", method="Search", code="OK", instance="router:9100"}'
        values: "0+60x70"
      - series: 'vpr_router_partial_results_total{instance="router:9100"}'
        values: "0x20 0+15x48"
      # another tier's requests are not router searches
      - series: 'vpr_rpc_requests_total{tier="shard", method="Search", code="OK", instance="shard-turin:9100"}'
        values: "0+600x70"
    alert_rule_test:
      - {eval_time: 4m, alertname: VprCoverageBelowOne, exp_alerts: []}
      - {eval_time: 9m, alertname: VprCoverageBelowOne, exp_alerts: []}  # partial for under 5m: pending
      - eval_time: 12m
        alertname: VprCoverageBelowOne
        exp_alerts:
          - exp_labels: {severity: page}
            exp_annotations:
              summary: "search coverage is 75%"
              description: "Some searches are answered without every city they asked for."

  - name: search p99 above 2s for 10m files a ticket; a slow route other than search does not
    interval: 15s
    input_series:
      # every search takes between 2.5s and 5s: p99 4.975s (linear within the bucket)
      - series: 'vpr_gateway_request_latency_seconds_bucket{route="/api/v1/search", method="POST", le="1"}'
        values: "0x80"
      - series: 'vpr_gateway_request_latency_seconds_bucket{route="/api/v1/search", method="POST", le="2.5"}'
        values: "0x80"
      - series: 'vpr_gateway_request_latency_seconds_bucket{route="/api/v1/search", method="POST", le="5"}'
        values: "0+10x80"
      - series: 'vpr_gateway_request_latency_seconds_bucket{route="/api/v1/search", method="POST", le="+Inf"}'
        values: "0+10x80"
      - series: 'vpr_gateway_request_latency_seconds_bucket{route="/api/v1/jobs", method="POST", le="5"}'
        values: "0x80"
      - series: 'vpr_gateway_request_latency_seconds_bucket{route="/api/v1/jobs", method="POST", le="+Inf"}'
        values: "0+100x80"
    alert_rule_test:
      - {eval_time: 9m, alertname: VprSearchLatencyP99High, exp_alerts: []}
      - eval_time: 12m
        alertname: VprSearchLatencyP99High
        exp_alerts:
          - exp_labels: {severity: ticket}
            exp_annotations: {summary: "search p99 is 4.975s (threshold 2s)"}

  - name: search p99 under 2s does not alert
    interval: 15s
    input_series:
      - series: 'vpr_gateway_request_latency_seconds_bucket{route="/api/v1/search", method="POST", le="0.5"}'
        values: "0+10x80"
      - series: 'vpr_gateway_request_latency_seconds_bucket{route="/api/v1/search", method="POST", le="+Inf"}'
        values: "0+10x80"
    alert_rule_test:
      - {eval_time: 15m, alertname: VprSearchLatencyP99High, exp_alerts: []}

  - name: an embedder refusing images for 2m files a ticket; one whose refusals stopped does not
    interval: 15s
    input_series:
      - series: 'vpr_embedder_images_rejected_total{backend="torch", instance="embedder-a:9100", tier="embedder"}'
        values: "0x8 0+5x20"  # refusing from 2m15s
      - series: 'vpr_embedder_images_rejected_total{backend="torch", instance="embedder-b:9100", tier="embedder"}'
        values: "3x28"  # refused some images long ago, none since
    alert_rule_test:
      - {eval_time: 2m, alertname: VprEmbedderQueueFull, exp_alerts: []}
      - {eval_time: 4m, alertname: VprEmbedderQueueFull, exp_alerts: []}  # refusing for under 2m: pending
      - eval_time: 5m
        alertname: VprEmbedderQueueFull
        exp_alerts:
          - exp_labels: {severity: ticket, instance: "embedder-a:9100"}
            exp_annotations:
              summary: "embedder embedder-a:9100 is refusing images: its queue is full"
              description: "Add embedder replicas, or raise max_queue if the machine has CPU to spare."
