"""python -m services.shard: settings from VPR_SHARD_* (and the shared VPR_MODEL, ...) variables, JSON logs,
/metrics, serve until SIGTERM (services.runtime.run_tier). Exit status: 0 after a drain, 2 for invalid
settings, 3 when the descriptor spec does not produce the gallery's model id."""

import sys

from services.runtime import run_tier
from services.shard.config import ShardSettings
from services.shard.server import create_server

if __name__ == "__main__":
    sys.exit(run_tier(ShardSettings, create_server))
