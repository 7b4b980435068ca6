"""python -m services.router [--config PATH]: settings from VPR_ROUTER_* variables over the configuration
file (--config or VPR_CONFIG), JSON logs, /metrics, serve until SIGTERM
(services.runtime.run_tier). Exit status: 0 after a drain, 2 for invalid settings."""

import sys

from services.router.config import RouterSettings
from services.router.server import create_server
from services.runtime import run_tier

if __name__ == "__main__":
    sys.exit(run_tier(RouterSettings, create_server))
