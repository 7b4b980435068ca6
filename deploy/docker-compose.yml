# The cluster on one Docker host: `docker compose -f deploy/docker-compose.yml up`.
# The gallery-build service builds the demo gallery into the `gallery` volume; the shards serve each city
# once it is published. Images: `docker compose build` from a registry's debian:bookworm-slim, or, with no
# registry, deploy/build-images.sh (debootstrap and pip download; README "The cluster" says how).
# deploy/docker-compose.host.yml runs the same stack on the host's network (tests/deploy/test_compose.py).
x-vpr: &vpr
  image: vpr:0.1.0
  build: {context: .., dockerfile: deploy/Dockerfile}
  volumes: ["gallery:/data/gallery"]
  configs: [{source: vpr-config, target: /etc/vpr/vpr.toml}]
  restart: unless-stopped

# Every tier and the CLI read deploy/vpr.toml, mounted by x-vpr; each service's environment overrides it
# with what differs per service.
x-vpr-env: &vpr-env
  VPR_CONFIG: /etc/vpr/vpr.toml

services:
  redis:  # Debian's redis-server (deploy/redis.Dockerfile); the other containers reach it over the network
    image: vpr-redis:0.1.0
    build: {context: .., dockerfile: deploy/redis.Dockerfile}
    command: ["--protected-mode", "no"]

  embedder:
    <<: *vpr
    command: ["python", "-m", "services.embedder"]
    deploy: {replicas: 2}
    environment:
      <<: *vpr-env
      VPR_EMBEDDER_HOST: 0.0.0.0
      VPR_EMBEDDER_PORT: "50051"
      VPR_EMBEDDER_METRICS_PORT: "9100"
      VPR_EMBEDDER_CACHE_REDIS_URL: redis://redis:6379/3
      VPR_EMBEDDER_ONNX_CACHE_DIR: /data/gallery/.onnx-cache
    healthcheck:
      test: ["CMD", "python", "-m", "services.probe", "127.0.0.1:50051"]
      interval: 5s
      start_period: 300s  # the first start exports the model to ONNX

  gallery-build:
    <<: *vpr
    restart: "no"
    environment: *vpr-env
    command: ["sh", "-c", "vpr --store /data/gallery --embedder embedder:50051 demo --no-serve
              --data /data/gallery/.demo-data && vpr --store /data/gallery gallery split milan 2"]
    depends_on: {embedder: {condition: service_healthy}}

  shard-turin: &shard
    <<: *vpr
    command: ["python", "-m", "services.shard"]
    environment: &shard-env
      <<: *vpr-env
      VPR_SHARD_HOST: 0.0.0.0
      VPR_SHARD_PORT: "50052"
      VPR_SHARD_METRICS_PORT: "9100"
      VPR_SHARD_STORE_ROOT: /data/gallery
      VPR_SHARD_CITY: turin
      VPR_SHARD_REGISTRY_REDIS_URL: redis://redis:6379/0
      VPR_SHARD_ADVERTISE_ADDRESS: shard-turin:50052
    depends_on: [redis]
  # milan is split into two partitions (gallery-build splits it), one service each, to show how a city
  # too big for one process runs (README "A city split into partitions"); scale each for replicas.
  shard-milan-p0:
    <<: *shard
    environment:
      <<: *shard-env
      VPR_SHARD_CITY: milan
      VPR_SHARD_PARTITION: "0"
      VPR_SHARD_ADVERTISE_ADDRESS: shard-milan-p0:50052
  shard-milan-p1:
    <<: *shard
    environment:
      <<: *shard-env
      VPR_SHARD_CITY: milan
      VPR_SHARD_PARTITION: "1"
      VPR_SHARD_ADVERTISE_ADDRESS: shard-milan-p1:50052
  shard-rome:
    <<: *shard
    environment:
      <<: *shard-env
      VPR_SHARD_CITY: rome
      VPR_SHARD_ADVERTISE_ADDRESS: shard-rome:50052

  router:
    <<: *vpr
    command: ["python", "-m", "services.router"]
    environment:
      <<: *vpr-env
      VPR_ROUTER_HOST: 0.0.0.0
      VPR_ROUTER_PORT: "50053"
      VPR_ROUTER_METRICS_PORT: "9100"
      VPR_ROUTER_REGISTRY_REDIS_URL: redis://redis:6379/0
      VPR_ROUTER_CACHE_REDIS_URL: redis://redis:6379/1
    ports: ["50053:50053"]
    depends_on: [redis]

  gateway:
    <<: *vpr
    command: ["python", "-m", "services.gateway"]
    environment:
      <<: *vpr-env
      VPR_GATEWAY_HOST: 0.0.0.0
      VPR_GATEWAY_PORT: "8080"
      VPR_GATEWAY_EMBEDDER_ADDR: embedder:50051
      VPR_GATEWAY_ROUTER_ADDR: router:50053
      VPR_GATEWAY_STORE_ROOT: /data/gallery
      VPR_GATEWAY_STORAGE_DIR: /data/gallery/.gateway
      VPR_GATEWAY_DATABASE_URL: sqlite:////data/gallery/.gateway/gateway.db
      VPR_GATEWAY_REDIS_URL: redis://redis:6379/2
      VPR_GATEWAY_ADMIN_USERNAME: admin
      VPR_GATEWAY_ADMIN_PASSWORD: ${VPR_ADMIN_PASSWORD:?set VPR_ADMIN_PASSWORD for the first admin}
      # Prometheus scrapes from another container, not loopback: /metrics then needs this token.
      VPR_GATEWAY_METRICS_TOKEN: ${VPR_METRICS_TOKEN:?set VPR_METRICS_TOKEN (16+ characters) for /metrics}
    ports: ["8080:8080"]
    depends_on: [router, embedder]

  prometheus:  # Debian's prometheus (deploy/prometheus.Dockerfile)
    image: vpr-prometheus:0.1.0
    build: {context: .., dockerfile: deploy/prometheus.Dockerfile}
    volumes:  # alerts.yml beside prometheus.yml, which names it in rule_files
      - ./prometheus/prometheus.yml:/etc/prometheus/prometheus.yml:ro
      - ./prometheus/alerts.yml:/etc/prometheus/alerts.yml:ro
    configs: [{source: gateway-metrics-token, target: /etc/prometheus/gateway-metrics-token}]
    ports: ["9090:9090"]

configs:
  vpr-config:
    file: ./vpr.toml
  gateway-metrics-token:  # the same token, as the file prometheus.yml's gateway job reads
    content: ${VPR_METRICS_TOKEN:?set VPR_METRICS_TOKEN (16+ characters) for /metrics}

volumes:
  gallery: {}
