"""python -m services.embedder: settings from VPR_EMBEDDER_* variables, JSON logs, /metrics, serve.

Exit status: 0 after a SIGTERM/SIGINT drain, 2 for invalid settings, 3 when the backend fails its
start-up probe against eager torch or the model cannot be loaded (nothing was served).
"""

from __future__ import annotations

import asyncio
import logging
import sys

from services.embedder.backends import BackendProbeError
from services.embedder.config import SettingsError, load_settings
from services.embedder.server import serve
from services.runtime import configure_logging, start_metrics
from vpr.errors import VPRError

log = logging.getLogger("services.embedder")


def main() -> int:
    try:
        settings = load_settings()
    except SettingsError as error:
        print(error, file=sys.stderr)
        return 2
    configure_logging(settings.log_level)
    metrics_port = start_metrics(settings)
    if metrics_port is not None:
        log.info("metrics on http://%s:%d/metrics", settings.host, metrics_port)
    try:
        asyncio.run(serve(settings))
    except (BackendProbeError, VPRError) as error:  # probe failed, or the model/checkpoint would not load
        log.error("refusing to serve: %s", error)
        return 3
    return 0


if __name__ == "__main__":
    sys.exit(main())
