#!/bin/sh
# Vendor the web interface's third-party assets (pinned, from the npm registry) into the folder the gateway
# serves: services/gateway/static/vendor/{leaflet,axe-core,topojson-client,world-atlas}. Needs npm at set-up
# time only, never at run time. The vendored files are not committed (static/vendor/.gitignore); without them
# the pages answer 503 naming them.
# world-atlas is Natural Earth's admin-0 countries as TopoJSON (the data public domain, the package ISC): the
# offline map's land and borders. 1:50m (756 KB, one request) is sharp at country zoom; 1:10m is 3.6 MB and
# 1:110m too coarse. Land is merged from the countries in the browser, so land-50m.json is not needed.
set -eu
LEAFLET_VERSION=1.9.4
AXE_VERSION=4.10.2
TOPOJSON_CLIENT_VERSION=3.1.0
WORLD_ATLAS_VERSION=2.0.2
root="$(cd "$(dirname "$0")/.." && pwd)"
vendor="$root/services/gateway/static/vendor"
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
npm install --prefix "$work" --no-save --no-audit --no-fund --ignore-scripts \
    "leaflet@$LEAFLET_VERSION" "axe-core@$AXE_VERSION" \
    "topojson-client@$TOPOJSON_CLIENT_VERSION" "world-atlas@$WORLD_ATLAS_VERSION" >&2
rm -rf "$vendor/leaflet" "$vendor/axe-core" "$vendor/topojson-client" "$vendor/world-atlas"
mkdir -p "$vendor/leaflet" "$vendor/axe-core" "$vendor/topojson-client" "$vendor/world-atlas"
cp -r "$work/node_modules/leaflet/dist/." "$vendor/leaflet/"
rm -f "$vendor/leaflet/"*.map "$vendor/leaflet/leaflet-src"*.js
cp "$work/node_modules/axe-core/axe.min.js" "$vendor/axe-core/"
cp "$work/node_modules/topojson-client/dist/topojson-client.min.js" "$vendor/topojson-client/"
cp "$work/node_modules/world-atlas/countries-50m.json" "$vendor/world-atlas/"
for package in leaflet axe-core topojson-client world-atlas; do
    cp "$work/node_modules/$package/LICENSE" "$vendor/$package/LICENSE"
done
echo "leaflet@$LEAFLET_VERSION axe-core@$AXE_VERSION topojson-client@$TOPOJSON_CLIENT_VERSION" \
    "world-atlas@$WORLD_ATLAS_VERSION" > "$vendor/VERSIONS"
echo "vendored leaflet@$LEAFLET_VERSION, axe-core@$AXE_VERSION, topojson-client@$TOPOJSON_CLIENT_VERSION and" \
    "world-atlas@$WORLD_ATLAS_VERSION into $vendor"
