"""Every tier reports bad settings the same way: one line per variable, as the operator typed it, exit 2."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize(
    "module, env, expected",
    [
        ("services.router", {"VPR_ROUTER_PORT": "x"}, "VPR_ROUTER_PORT: Input should be a valid integer"),
        ("services.shard", {"VPR_SHARD_CITY": "turin"}, "VPR_SHARD_STORE_ROOT: Field required"),
        (
            "services.shard",
            {"VPR_SHARD_CITY": "turin", "VPR_SHARD_STORE_ROOT": "/tmp", "VPR_LONG_SIDES": "9"},
            "VPR_LONG_SIDES: long sides must be distinct, each 32 to 4096 pixels, got '9'",
        ),
        ("services.embedder", {"VPR_ENGINE": "tensorrt"}, "VPR_ENGINE: Input should be 'onnxruntime' or 'torch'"),
        ("services.gateway", {"VPR_GATEWAY_PORT": "-1"}, "VPR_GATEWAY_PORT: Input should be greater than or equal"),
    ],
)
def test_a_tier_with_bad_settings_names_the_variable_and_exits_2(module, env, expected):
    clean = {k: v for k, v in os.environ.items() if not k.startswith("VPR_")}
    done = subprocess.run(
        [sys.executable, "-m", module], cwd=ROOT, env={**clean, **env}, capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 2, done.stderr
    assert expected in done.stderr and "Traceback" not in done.stderr
    assert done.stderr.startswith(f"invalid {module.split('.')[1]} settings:")


def test_tiers_stop_on_signals_where_the_loop_has_no_signal_handlers():
    """Windows' event loops raise NotImplementedError for add_signal_handler: a plain handler stands in."""
    import asyncio
    import os
    import signal

    from services.runtime import stop_on_signals

    class LoopWithoutSignalHandlers(asyncio.SelectorEventLoop):
        def add_signal_handler(self, sig, callback, *args):
            raise NotImplementedError

    previous = {sig: signal.getsignal(sig) for sig in (signal.SIGTERM, signal.SIGINT)}
    loop = LoopWithoutSignalHandlers()

    async def stopped_by_sigterm() -> bool:
        stop = asyncio.Event()
        stop_on_signals(asyncio.get_running_loop(), stop)
        os.kill(os.getpid(), signal.SIGTERM)
        await asyncio.wait_for(stop.wait(), 5)
        return stop.is_set()

    try:
        assert loop.run_until_complete(stopped_by_sigterm())
    finally:
        loop.close()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
