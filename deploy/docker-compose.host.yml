# deploy/docker-compose.yml on the host's network, as tests/deploy/test_compose.py runs it: every container
# listens on 127.0.0.1 alone, each on a port of its own (nothing is published; no traffic leaves the host),
# one embedder, and the gallery in a host folder, so that the test can read what the containers built:
#   VPR_GALLERY_DIR=DIR VPR_ADMIN_PASSWORD=... VPR_METRICS_TOKEN=... \
#     docker compose -f deploy/docker-compose.yml -f deploy/docker-compose.host.yml up -d
# The normal file keeps its service names and ports; this one only overrides. Ports: Redis 26379, embedder
# 26051, shards 26052 and 26054-26056, router 26053, gateway 26080, Prometheus 26090, metrics 26101-26107.
# VPR_DEMO_PANORAMAS and VPR_DEMO_QUERIES size the demo gallery (the test builds a tiny one).
x-host: &host
  network_mode: host
  volumes: !override ["${VPR_GALLERY_DIR:?set VPR_GALLERY_DIR, the host folder for the gallery}:/data/gallery"]

services:
  redis:
    network_mode: host
    command: !override ["--bind", "127.0.0.1", "--port", "26379"]

  embedder:
    <<: *host
    deploy: {replicas: 1}  # two would want one port
    environment:
      VPR_EMBEDDER_HOST: 127.0.0.1
      VPR_EMBEDDER_PORT: "26051"
      VPR_EMBEDDER_METRICS_PORT: "26101"
      VPR_EMBEDDER_CACHE_REDIS_URL: redis://127.0.0.1:26379/3
    healthcheck:
      test: ["CMD", "python", "-m", "services.probe", "127.0.0.1:26051"]

  gallery-build:
    <<: *host
    command: !override ["sh", "-c", "vpr --store /data/gallery --embedder 127.0.0.1:26051 demo --no-serve
              --data /data/gallery/.demo-data --panoramas ${VPR_DEMO_PANORAMAS:-100} --queries ${VPR_DEMO_QUERIES:-60}
              && vpr --store /data/gallery gallery split milan 2"]

  shard-turin:
    <<: *host
    environment: &shard-env
      VPR_SHARD_HOST: 127.0.0.1
      VPR_SHARD_PORT: "26052"
      VPR_SHARD_METRICS_PORT: "26102"
      VPR_SHARD_REGISTRY_REDIS_URL: redis://127.0.0.1:26379/0
      VPR_SHARD_ADVERTISE_ADDRESS: 127.0.0.1:26052
  shard-milan-p0:
    <<: *host
    environment:
      <<: *shard-env
      VPR_SHARD_PORT: "26054"
      VPR_SHARD_METRICS_PORT: "26103"
      VPR_SHARD_ADVERTISE_ADDRESS: 127.0.0.1:26054
  shard-milan-p1:
    <<: *host
    environment:
      <<: *shard-env
      VPR_SHARD_PORT: "26055"
      VPR_SHARD_METRICS_PORT: "26104"
      VPR_SHARD_ADVERTISE_ADDRESS: 127.0.0.1:26055
  shard-rome:
    <<: *host
    environment:
      <<: *shard-env
      VPR_SHARD_PORT: "26056"
      VPR_SHARD_METRICS_PORT: "26105"
      VPR_SHARD_ADVERTISE_ADDRESS: 127.0.0.1:26056

  router:
    <<: *host
    ports: !reset []
    environment:
      VPR_ROUTER_HOST: 127.0.0.1
      VPR_ROUTER_PORT: "26053"
      VPR_ROUTER_METRICS_PORT: "26106"
      VPR_ROUTER_REGISTRY_REDIS_URL: redis://127.0.0.1:26379/0
      VPR_ROUTER_CACHE_REDIS_URL: redis://127.0.0.1:26379/1

  gateway:
    <<: *host
    ports: !reset []
    environment:
      VPR_GATEWAY_HOST: 127.0.0.1
      VPR_GATEWAY_PORT: "26080"
      VPR_GATEWAY_EMBEDDER_ADDR: 127.0.0.1:26051
      VPR_GATEWAY_ROUTER_ADDR: 127.0.0.1:26053
      VPR_GATEWAY_REDIS_URL: redis://127.0.0.1:26379/2

  prometheus:
    network_mode: host
    ports: !reset []
    volumes: !override
      - ./prometheus/prometheus.host.yml:/etc/prometheus/prometheus.yml:ro
      - ./prometheus/alerts.yml:/etc/prometheus/alerts.yml:ro
    command: !override ["--config.file=/etc/prometheus/prometheus.yml", "--web.listen-address=127.0.0.1:26090"]
