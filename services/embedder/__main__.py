"""python -m services.embedder [--config PATH]: settings from VPR_EMBEDDER_* (and the shared VPR_MODEL,
VPR_ENGINE, ...) variables over the configuration file (--config or VPR_CONFIG), JSON logs, /metrics, serve
until SIGTERM (services.runtime.run_tier).

Exit status: 0 after a SIGTERM/SIGINT drain, 2 for invalid settings, 3 when the backend fails its
start-up probe against eager torch or the model cannot be loaded (nothing was served).
"""

import sys

from services.embedder.config import EmbedderSettings
from services.embedder.server import create_server
from services.runtime import run_tier

if __name__ == "__main__":
    sys.exit(run_tier(EmbedderSettings, create_server))
