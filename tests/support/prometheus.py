"""A real Prometheus for the tests: Debian's `prometheus` binary on a free loopback port, its TSDB in a temporary
folder, and its config derived from deploy/prometheus/prometheus.yml (one source of truth: the test swaps the
compose host names for loopback addresses, it does not keep a second config).

Installed by scripts/install-prometheus.sh (`make test` runs it).
"""

from __future__ import annotations

import json
import math
import shutil
import subprocess
from pathlib import Path

import httpx
import yaml

from tests.support.cluster import ROOT, free_port, wait_until

DEPLOY = ROOT / "deploy"
CONFIG = DEPLOY / "prometheus" / "prometheus.yml"
ALERTS = DEPLOY / "prometheus" / "alerts.yml"
ALERTS_TEST = DEPLOY / "prometheus" / "alerts_test.yml"
DASHBOARD = DEPLOY / "grafana" / "vpr-dashboard.json"
PROMETHEUS = shutil.which("prometheus")
PROMTOOL = shutil.which("promtool")


def missing() -> str | None:
    """Why the Prometheus tests cannot run here, or None."""
    if not PROMETHEUS or not PROMTOOL:
        return "prometheus/promtool are not installed (bash scripts/install-prometheus.sh)"
    return None


def dashboard_queries() -> list[tuple[str, str]]:
    """(panel title, PromQL) for every target of every panel in the Grafana dashboard, rows' panels included."""

    def panels(items):
        for panel in items:
            yield panel
            yield from panels(panel.get("panels", []))

    dashboard = json.loads(DASHBOARD.read_text())
    return [(p["title"], t["expr"]) for p in panels(dashboard["panels"]) for t in p.get("targets", []) if "expr" in t]


def local_config(targets: dict[str, list[str]], token_file: Path, rule_files: list[Path], interval: str) -> dict:
    """prometheus.yml as the test cluster needs it: each compose target ("embedder:9100") replaced by the loopback
    addresses in `targets` (an empty list drops it: that tier is not in the test cluster), the gateway token read
    from `token_file`, scrapes and rule evaluations every `interval`.

    The Kubernetes jobs are dropped: there is no API server here, and Debian builds Prometheus without
    kubernetes_sd_configs (its promtool refuses the real file for that reason alone)."""
    config = yaml.safe_load(CONFIG.read_text())
    named = {t for job in config["scrape_configs"] for group in job.get("static_configs", []) for t in group["targets"]}
    assert named == set(targets), f"prometheus.yml's compose targets changed: {sorted(named ^ set(targets))}"
    config["global"].update(scrape_interval=interval, evaluation_interval=interval, scrape_timeout=interval)
    config["rule_files"] = [str(path) for path in rule_files]
    jobs = []
    for job in config["scrape_configs"]:
        if "kubernetes_sd_configs" in job:
            continue
        for group in job["static_configs"]:
            group["targets"] = [address for target in group["targets"] for address in targets[target]]
        job["static_configs"] = [group for group in job["static_configs"] if group["targets"]]
        if "authorization" in job:
            job["authorization"]["credentials_file"] = str(token_file)
        jobs.append(job)
    config["scrape_configs"] = jobs
    return config


def quick_rules(folder: Path, hold: str) -> Path:
    """alerts.yml with every rule's `for:` shortened to `hold`: production waits 1 to 10 minutes before an alert
    fires, far longer than a test may take. The expressions are the real ones; alerts_test.yml checks the real
    `for:` durations with promtool."""
    rules = yaml.safe_load(ALERTS.read_text())
    for group in rules["groups"]:
        for rule in group["rules"]:
            if "for" in rule:
                rule["for"] = hold
    path = folder / "alerts.yml"
    path.write_text(yaml.safe_dump(rules, sort_keys=False))
    return path


class PrometheusServer:
    """`prometheus` with `config` on 127.0.0.1:<free port>; query() and alerts() read its HTTP API."""

    def __init__(self, folder: Path, config: dict):
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.config_file = self.folder / "prometheus.yml"
        self.config_file.write_text(yaml.safe_dump(config, sort_keys=False))
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.log_path = self.folder / "prometheus.log"
        self.process: subprocess.Popen | None = None

    def start(self, timeout_s: float = 30.0) -> PrometheusServer:
        with open(self.log_path, "ab") as log:
            self.process = subprocess.Popen(
                [
                    PROMETHEUS,
                    f"--config.file={self.config_file}",
                    f"--storage.tsdb.path={self.folder / 'data'}",
                    f"--web.listen-address=127.0.0.1:{self.port}",
                    "--log.level=warn",
                ],
                stdout=log,
                stderr=log,
            )
        wait_until(lambda: self.process.poll() is not None or self._ready(), timeout_s, 0.2, "prometheus ready")
        if self.process.poll() is not None:
            raise RuntimeError(f"prometheus exited: {self.log_path.read_text()[-2000:]}")
        return self

    def _ready(self) -> bool:
        try:
            return httpx.get(f"{self.url}/-/ready", timeout=1).status_code == 200
        except httpx.HTTPError:
            return False

    def api(self, path: str, **params):
        response = httpx.get(f"{self.url}/api/v1/{path}", params=params, timeout=10)
        body = response.json()
        assert body["status"] == "success", body
        return body["data"]

    def query(self, expr: str) -> list[tuple[dict, float]]:
        """An instant query's samples as (labels, value); NaN and Inf come back as floats."""
        data = self.api("query", query=expr)
        assert data["resultType"] == "vector", (expr, data["resultType"])
        return [(sample["metric"], float(sample["value"][1])) for sample in data["result"]]

    def positive(self, expr: str) -> bool:
        """The query has samples and every one is a finite number above zero."""
        samples = self.query(expr)
        return bool(samples) and all(math.isfinite(v) and v > 0 for _, v in samples)

    def targets(self) -> list[dict]:
        return self.api("targets", state="active")["activeTargets"]

    def alerts(self, name: str) -> list[dict]:
        return [a for a in self.api("alerts")["alerts"] if a["labels"].get("alertname") == name]

    def stop(self) -> None:
        if self.process and self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(10)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(10)


def promtool(*arguments: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([PROMTOOL, *arguments], cwd=cwd, capture_output=True, text=True, timeout=60)
