#!/usr/bin/env bash
# Docker for tests/deploy/test_compose.py: Debian's docker.io and debootstrap, and Docker Compose v2, which
# bookworm lacks, from Debian trixie's docker-compose package (a static Go binary; its SHA-256 pinned here).
# Starts dockerd when none answers. Installs only what is missing.
set -euo pipefail
COMPOSE_DEB=pool/main/d/docker-compose/docker-compose_2.26.1-4_amd64.deb
COMPOSE_SHA256=47681197cb2b1ab88206b42a1a92fc75f50d9530a6322d03494a473eed0408ea
MIRROR=${VPR_DEBIAN_MIRROR:-http://deb.debian.org/debian}
export DEBIAN_FRONTEND=noninteractive

if ! command -v dockerd >/dev/null || ! command -v debootstrap >/dev/null; then
  echo "install-docker: installing Debian's docker.io and debootstrap" >&2
  apt-get update -qq
  apt-get install -y -qq --no-install-recommends docker.io debootstrap >/dev/null
fi
if ! docker compose version >/dev/null 2>&1; then
  echo "install-docker: installing Docker Compose from Debian trixie ($COMPOSE_DEB)" >&2
  deb=$(mktemp --suffix=.deb)
  trap 'rm -f "$deb"' EXIT
  curl -fsS --retry 3 -o "$deb" "$MIRROR/$COMPOSE_DEB"
  echo "$COMPOSE_SHA256  $deb" | sha256sum -c --quiet
  dpkg -i "$deb" >/dev/null
fi
if ! docker info >/dev/null 2>&1; then
  echo "install-docker: starting dockerd" >&2
  mkdir -p /var/log
  nohup dockerd >/var/log/dockerd.log 2>&1 &
  for _ in $(seq 1 60); do docker info >/dev/null 2>&1 && exit 0; sleep 1; done
  echo "install-docker: dockerd did not come up; see /var/log/dockerd.log" >&2
  exit 1
fi
