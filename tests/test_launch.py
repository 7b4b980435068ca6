"""The README's run command: the whole cluster from one command, on a tiny demo gallery."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def run_launcher(tmp_path, *extra):
    return subprocess.Popen(
        [sys.executable, "-m", "services.launch", "--store", str(tmp_path / "store"), "--data", str(tmp_path / "data"),
         "--state", str(tmp_path / "state"), "--embedders", "2", "--panoramas", "2", "--queries", "1", *extra],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        env={**os.environ, "VPR_EMBEDDER_INPUT_LONG_SIDE": "128"})


def read_until(process, marker: str, timeout_s: float) -> str:
    seen, deadline = [], time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        line = process.stdout.readline()
        if not line and process.poll() is not None:
            break
        seen.append(line)
        if marker in line:
            return "".join(seen)
    pytest.fail(f"no {marker!r} within {timeout_s}s; output:\n{''.join(seen)}")


def test_cluster_comes_up_searches_and_stops_cleanly(tmp_path):
    process = run_launcher(tmp_path)
    try:
        output = read_until(process, "Ctrl-C stops everything", 240)
        assert "gallery: built turin, milan, rome" in output
        command = next(line for line in output.splitlines() if "search it:" in line).split("search it:")[1].split()
        searched = subprocess.run([sys.executable, "-m", "vpr.cli", *command[1:], "--format", "json"], cwd=ROOT,
                                  capture_output=True, text=True, timeout=60)
        assert searched.returncode == 0, searched.stderr
        assert '"gallery_version": "v000001"' in searched.stdout
        process.send_signal(signal.SIGINT)
        assert process.wait(timeout=30) == 0
    finally:
        if process.poll() is None:
            process.kill()
    # A later start reuses the gallery instead of rebuilding it.
    again = run_launcher(tmp_path, "--exit-when-ready")
    output = read_until(again, "cluster up", 120)
    assert "gallery: reused" in output
    assert again.wait(timeout=30) == 0
