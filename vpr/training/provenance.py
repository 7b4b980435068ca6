"""What a checkpoint records of the code that made it."""

from __future__ import annotations

import subprocess
from pathlib import Path


def code_commit() -> str:
    """The git commit of this checkout, or "" outside one."""
    try:
        return subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=Path(__file__).parent, capture_output=True, text=True, timeout=10
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return ""
