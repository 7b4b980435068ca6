#!/usr/bin/env bash
# Debian's chromium for the browser tests (playwright drives it; playwright's own browser download
# does not work on these machines). Installs only when it is missing.
set -euo pipefail
if [ -x /usr/bin/chromium ]; then exit 0; fi
echo "install-browser: installing Debian's chromium" >&2
export DEBIAN_FRONTEND=noninteractive
apt-get update -qq
apt-get install -y -qq chromium >/dev/null
