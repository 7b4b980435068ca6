"""The gateway's Prometheus metrics (module level: one set per process, whatever the number of apps)."""

from prometheus_client import Counter, Gauge, Histogram

REQUESTS = Counter("vpr_gateway_requests_total", "HTTP requests", ["route", "method", "status"])
LATENCY = Histogram(
    "vpr_gateway_request_latency_seconds",
    "HTTP request latency",
    ["route", "method"],
    buckets=(0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30),
)
UPLOAD_BYTES = Counter("vpr_gateway_upload_bytes_total", "request body bytes received", ["route"])
ACTIVE_SESSIONS = Gauge("vpr_gateway_active_sessions", "web sessions active within the idle limit")
TIER_LATENCY = Histogram(
    "vpr_gateway_tier_latency_seconds",
    "time spent in a downstream tier per search",
    ["tier"],
    buckets=(0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10),
)
SEARCHES = Counter("vpr_gateway_searches_total", "searches by endpoint and outcome", ["endpoint", "status"])
