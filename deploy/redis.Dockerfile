# The cluster's Redis (shard registry, router cache, gateway rate limits): Debian's package on the same base
# as deploy/Dockerfile. Nothing is kept on disk; the compose file passes the rest of the command line.
ARG BASE=debian:bookworm-slim
FROM ${BASE}
RUN apt-get update \
 && apt-get install -y --no-install-recommends redis-server \
 && rm -rf /var/lib/apt/lists/*
USER redis
EXPOSE 6379
ENTRYPOINT ["redis-server", "--save", "", "--appendonly", "no"]
