"""python -m services.shard [--config PATH]: settings from VPR_SHARD_* (and the shared VPR_MODEL, ...)
variables over the configuration file (--config or VPR_CONFIG), JSON logs,
/metrics, serve until SIGTERM (services.runtime.run_tier). Exit status: 0 after a drain, 2 for invalid
settings, 3 when the descriptor spec does not produce the gallery's model id."""

import sys

from services.runtime import run_tier
from services.shard.config import ShardSettings
from services.shard.server import create_server

if __name__ == "__main__":
    sys.exit(run_tier(ShardSettings, create_server))
