#!/usr/bin/env bash
# Vendor the web interface's third-party assets (pinned, from the npm registry) into the folder the gateway
# serves: services/gateway/static/vendor/{leaflet,axe-core}. Needs npm at set-up time only, never at run time.
# The vendored files are not committed (static/vendor/.gitignore); without them the pages answer 503 naming them.
set -euo pipefail
LEAFLET_VERSION=1.9.4
AXE_VERSION=4.10.2
root="$(cd "$(dirname "$0")/.." && pwd)"
vendor="$root/services/gateway/static/vendor"
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
npm install --prefix "$work" --no-save --no-audit --no-fund --ignore-scripts \
    "leaflet@$LEAFLET_VERSION" "axe-core@$AXE_VERSION" >&2
rm -rf "$vendor/leaflet" "$vendor/axe-core"
mkdir -p "$vendor/leaflet" "$vendor/axe-core"
cp -r "$work/node_modules/leaflet/dist/." "$vendor/leaflet/"
rm -f "$vendor/leaflet/"*.map "$vendor/leaflet/leaflet-src"*.js
cp "$work/node_modules/axe-core/axe.min.js" "$vendor/axe-core/"
cp "$work/node_modules/leaflet/LICENSE" "$vendor/leaflet/LICENSE"
cp "$work/node_modules/axe-core/LICENSE" "$vendor/axe-core/LICENSE"
echo "leaflet@$LEAFLET_VERSION axe-core@$AXE_VERSION" > "$vendor/VERSIONS"
echo "vendored leaflet@$LEAFLET_VERSION and axe-core@$AXE_VERSION into $vendor"
