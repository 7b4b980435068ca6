"""The README's run command: the whole cluster from one command, on a tiny demo gallery."""

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
from prometheus_client.parser import text_string_to_metric_families

ROOT = Path(__file__).resolve().parents[2]


def run_launcher(tmp_path, *extra):
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "services.launch",
            "--store",
            str(tmp_path / "store"),
            "--data",
            str(tmp_path / "data"),
            "--state",
            str(tmp_path / "state"),
            "--embedders",
            "2",
            "--panoramas",
            "2",
            "--queries",
            "1",
            *extra,
        ],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        # multi-scale as served (320+512 by default), at small sizes; the launcher hands both to the shards
        env={**os.environ, "VPR_INPUT_LONG_SIDE": "128", "VPR_LONG_SIDES": "128,192"},
    )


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


def vpr_cli(*arguments: str, timeout: float) -> subprocess.CompletedProcess:
    """`python -m vpr.cli ARGUMENTS` from the repository root, its output captured as text."""
    return subprocess.run(
        [sys.executable, "-m", "vpr.cli", *arguments], cwd=ROOT, capture_output=True, text=True, timeout=timeout
    )


def child_pid(parent: int, module: str) -> int:
    """The pid of `parent`'s child running `python -m module` (from /proc: no process library needed)."""
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            ppid = int(stat.read_text().rsplit(")", 1)[1].split()[1])
            arguments = (stat.parent / "cmdline").read_bytes().split(b"\0")
        except (OSError, ValueError, IndexError):
            continue
        if ppid == parent and module.encode() in arguments:
            return int(stat.parent.name)
    raise AssertionError(f"no child of {parent} runs {module}")


def test_cluster_comes_up_searches_and_stops_cleanly(tmp_path):
    first = run_launcher(tmp_path, "--exit-when-ready")
    assert "gallery: built turin, milan, rome" in read_until(first, "cluster up", 240)
    assert first.wait(timeout=30) == 0
    # A later start reuses the gallery instead of rebuilding it.
    process = run_launcher(tmp_path, "--metrics")
    try:
        output = read_until(process, "Ctrl-C stops everything", 120)
        assert "gallery: reused" in output
        command = next(line for line in output.splitlines() if "search it:" in line).split("search it:")[1].split()
        searched = vpr_cli(*command[1:], "--format", "json", timeout=60)
        assert searched.returncode == 0, searched.stderr
        assert '"gallery_version": "v000001"' in searched.stdout
        # A build through the cluster embeds on the embedder replicas and returns once the
        # router sees every turin replica serving the new version.
        embedder, router = command[command.index("--embedder") + 1], command[command.index("--router") + 1]
        extra = tmp_path / "extra.csv"
        extra.write_text(f"path,lat,lng\n{command[-1]},45.0703,7.6869\n")
        built = vpr_cli(
            "--quiet",
            "--store",
            str(tmp_path / "store"),
            "--embedder",
            embedder,
            "--router",
            router,
            "gallery",
            "update",
            "turin",
            str(extra),
            timeout=120,
        )
        assert built.returncode == 0, built.stderr
        assert '"version": "v000002"' in built.stdout and '"embedded": 1' in built.stdout
        searched = vpr_cli(*command[1:-2], "search", "--city", "turin", command[-1], "--format", "json", timeout=60)
        assert searched.returncode == 0, searched.stderr
        assert '"gallery_version": "v000002"' in searched.stdout and "v000001" not in searched.stdout
        # The gateway answers the same search over HTTP, with the demo key the launcher printed.
        gateway = re.search(r"gateway at (http://\S+);", output).group(1)
        key = re.search(r"API key \(user id \d+\): (\S+)", output).group(1)
        remote = vpr_cli(
            "search",
            "--gateway",
            gateway,
            "--api-key",
            key,
            "--city",
            "turin",
            command[-1],
            "--format",
            "json",
            timeout=60,
        )
        assert remote.returncode == 0, remote.stderr
        over_http = json.loads(remote.stdout)[0]["predictions"]
        over_grpc = json.loads(searched.stdout)[0]["predictions"]
        assert [(p["item_key"], p["gallery_version"]) for p in over_http] == [
            (p["item_key"], p["gallery_version"]) for p in over_grpc
        ]
        # --metrics: every tier's /metrics, printed, counts the searches above under its own tier
        listed = next(line for line in output.splitlines() if line.startswith("metrics: ")).split()[1:]
        metrics = dict(zip(listed[::2], (url.rstrip(",") for url in listed[1::2])))
        assert set(metrics) == {"embedder-0", "embedder-1", "shard-turin", "shard-milan", "shard-rome"} | {
            "router",
            "gateway",
        }
        searches: dict[str, float] = {}  # per process: the searches its own metrics counted
        for name, url in metrics.items():
            tier = name.split("-")[0]
            for family in text_string_to_metric_families(httpx.get(url, timeout=10).text):
                for sample in family.samples:
                    if sample.name == "vpr_gateway_requests_total" and sample.labels["route"] == "/api/v1/search":
                        searches[name] = searches.get(name, 0) + sample.value
                    elif sample.name == "vpr_rpc_requests_total" and sample.labels["tier"] == tier:
                        if sample.labels["method"] in ("Embed", "Search"):
                            searches[name] = searches.get(name, 0) + sample.value
        assert searches["gateway"] >= 1 and searches["router"] >= 3, searches
        assert all(searches.get(f"shard-{city}", 0) >= 1 for city in ("turin", "milan", "rome")), searches
        assert searches.get("embedder-0", 0) + searches.get("embedder-1", 0) >= 3, searches
        # `vpr eval` through the cluster: the database is built as a new city through the embedders, the
        # launcher starts its shard (Redis registration), and the queries go through the gateway, re-ranked.
        queries = tmp_path / "data" / "turin" / "queries.csv"
        evaluated = vpr_cli(
            "--quiet",
            "--store",
            str(tmp_path / "store"),
            "--embedder",
            embedder,
            "--router",
            router,
            "eval",
            "--gateway",
            gateway,
            "--api-key",
            key,
            "--database",
            str(queries),
            "--queries",
            str(queries),
            "--city",
            "evaluation",
            "--rerank",
            "-k",
            "1",
            "--out",
            str(tmp_path / "eval"),
            timeout=180,
        )
        assert evaluated.returncode == 0, evaluated.stderr
        assert "1 queries, positives within 25 m: R@1 1.000" in evaluated.stdout
        report = json.loads((tmp_path / "eval" / "report.json").read_text())
        assert report["settings"]["through"] == "gateway" and report["gallery_versions"] == ["v000001"]
        # A crashed tier is started again, on its port, by the launcher alone: the same search answers.
        os.kill(child_pid(process.pid, "services.router"), signal.SIGKILL)
        restarted = read_until(process, "router restarted", 60)
        assert "router exited with code -9; restarting it in 1s" in restarted
        deadline, again = time.monotonic() + 60, None
        while time.monotonic() < deadline and (again is None or again.returncode != 0):
            again = vpr_cli(*command[1:], "--format", "json", timeout=60)
        assert again.returncode == 0, again.stderr
        assert json.loads(again.stdout)[0]["predictions"]
        process.send_signal(signal.SIGINT)
        assert process.wait(timeout=30) == 0
    finally:
        if process.poll() is None:
            process.kill()
