#!/usr/bin/env bash
# Debian's prometheus (with promtool) for tests/deploy/test_prometheus.py, which starts its own server on a
# free loopback port. Installs only when it is missing. The package's own service must not start and hold
# :9090, so the install runs under a policy-rc.d that forbids starting services (when the machine has none
# already); recommends (node-exporter, another service) are left out.
set -euo pipefail
if [ -x /usr/bin/prometheus ] && [ -x /usr/bin/promtool ]; then exit 0; fi
echo "install-prometheus: installing Debian's prometheus" >&2
export DEBIAN_FRONTEND=noninteractive
policy=/usr/sbin/policy-rc.d
if [ ! -e "$policy" ]; then
  printf '#!/bin/sh\nexit 101\n' >"$policy"
  chmod +x "$policy"
  trap 'rm -f "$policy"' EXIT
fi
apt-get update -qq
apt-get install -y -qq --no-install-recommends prometheus >/dev/null
