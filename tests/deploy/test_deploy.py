"""deploy/ is checked against the Kubernetes schemas and against the code it runs.

No Kubernetes cluster runs here, so the manifests are validated rather than applied: schemas
(kubernetes-validate ships them), and the images, ports, env vars and commands that the compose
file and the manifests name must be the ones the services actually read. The compose stack itself
is built and run for real by test_compose.py.
"""

import importlib.util
import os
import re
import subprocess
from pathlib import Path

import kubernetes_validate
import pytest
import yaml

ROOT = Path(__file__).resolve().parents[2]
K8S = sorted((ROOT / "deploy" / "k8s").glob("*.yaml"))
COMPOSE = yaml.safe_load((ROOT / "deploy" / "docker-compose.yml").read_text())
KUBERNETES_VERSION = "1.33"


def settings_for(tier: str):
    if tier == "EMBEDDER":
        from services.embedder.config import EmbedderSettings as settings
    elif tier == "SHARD":
        from services.shard.config import ShardSettings as settings
    elif tier == "ROUTER":
        from services.router.config import RouterSettings as settings
    elif tier == "GATEWAY":
        from services.gateway.config import GatewaySettings as settings
    else:
        raise AssertionError(f"no service reads VPR_{tier}_*")
    return settings


def k8s_documents():
    return [(path.name, doc) for path in K8S for doc in yaml.safe_load_all(path.read_text()) if doc]


def containers():
    for name, doc in k8s_documents():
        spec = doc.get("spec", {})
        template = spec.get("template") or spec.get("jobTemplate", {}).get("spec", {}).get("template")
        for container in (template or {}).get("spec", {}).get("containers", []):
            yield name, container


def compose_services():
    for name, service in COMPOSE["services"].items():
        if service.get("image", "").startswith("vpr:"):
            yield name, service


@pytest.mark.parametrize("name, doc", k8s_documents(), ids=lambda v: v if isinstance(v, str) else v["kind"])
def test_manifest_is_valid_against_the_kubernetes_schema(name, doc):
    kubernetes_validate.validate(doc, KUBERNETES_VERSION, strict=True)


def env_names(source):
    if isinstance(source, dict):
        return list(source)
    return [entry["name"] for entry in source]


def all_env():
    for name, container in containers():
        yield f"k8s {name}", env_names(container.get("env", []))
    for name, service in compose_services():
        yield f"compose {name}", env_names(service.get("environment", {}))


def test_every_env_var_is_a_setting_the_service_reads():
    checked = 0
    for where, names in all_env():
        for variable in names:
            match = re.match(r"^VPR_([A-Z]+)_(\w+)$", variable)
            if not match:
                continue
            settings = settings_for(match.group(1))
            assert match.group(2).lower() in settings.model_fields, (
                f"{where}: {variable} is not read by {settings.__name__}"
            )
            checked += 1
    assert checked > 20


def test_one_image_and_real_commands_everywhere():
    images = {c["image"] for _, c in containers() if c["image"].startswith("vpr")}
    images |= {s["image"] for _, s in compose_services()}
    assert images == {"vpr:0.1.0"}
    commands = [c.get("command", []) for _, c in containers()] + [s.get("command", []) for _, s in compose_services()]
    modules = {cmd[2] for cmd in commands if cmd[:2] == ["python", "-m"]}
    assert modules == {"services.embedder", "services.shard", "services.router", "services.gateway"}
    for module in modules:
        assert importlib.util.find_spec(f"{module}.__main__") is not None, module


def test_ports_agree_between_compose_manifests_and_probes():
    for name, container in containers():
        env = {e["name"]: e.get("value") for e in container.get("env", [])}
        port_vars = [v for k, v in env.items() if re.match(r"^VPR_[A-Z]+_PORT$", k)]
        if not port_vars or "VPR_GATEWAY_PORT" in env:
            continue
        grpc_port = int(port_vars[0])
        declared = {p["name"]: p["containerPort"] for p in container["ports"]}
        assert declared["grpc"] == grpc_port, name
        # Probes go to the plaintext health port: under mutual TLS the kubelet's probe has no certificate.
        health_port = int(next(v for k, v in env.items() if k.endswith("_HEALTH_PORT")))
        assert declared["health"] == health_port != grpc_port, name
        for probe in ("startupProbe", "readinessProbe", "livenessProbe"):
            if probe in container or probe != "startupProbe":
                assert container[probe]["grpc"]["port"] == health_port, f"{name} {probe}"
        metrics = [v for k, v in env.items() if k.endswith("_METRICS_PORT")]
        assert metrics and declared["metrics"] == int(metrics[0]), name
    for name, service in compose_services():
        env = service.get("environment", {})
        for key, value in env.items():
            if key.endswith("_ADVERTISE_ADDRESS"):
                assert value.split(":")[1] == next(v for k, v in env.items() if re.match(r"^VPR_[A-Z]+_PORT$", k))


def test_gateway_manifest_serves_https_and_probes_its_port():
    docs = {doc["kind"]: doc for name, doc in k8s_documents() if name == "gateway.yaml"}
    [container] = docs["Deployment"]["spec"]["template"]["spec"]["containers"]
    env = {e["name"]: e.get("value") for e in container["env"]}
    port = int(env["VPR_GATEWAY_PORT"])
    assert container["ports"][0]["containerPort"] == port
    assert container["readinessProbe"]["httpGet"] == {"path": "/readyz", "port": port}
    assert docs["Ingress"]["spec"]["tls"] and docs["Service"]["spec"]["ports"][0]["targetPort"] == port
    secret_keys = {e["valueFrom"]["secretKeyRef"]["key"] for e in container["env"] if "valueFrom" in e}
    secrets = next(doc for name, doc in k8s_documents() if doc["kind"] == "Secret")
    assert secret_keys <= set(secrets["stringData"])


def test_prometheus_scrapes_every_compose_tier():
    config = yaml.safe_load((ROOT / "deploy" / "prometheus" / "prometheus.yml").read_text())
    targets = {
        t.split(":")[0]
        for job in config["scrape_configs"]
        for sc in job.get("static_configs", [])
        for t in sc["targets"]
    }
    tiers = {name for name, service in compose_services() if "services." in " ".join(service.get("command", []))}
    assert tiers <= targets


def test_prometheus_loads_the_alerting_rules_wherever_it_runs():
    """rule_files names alerts.yml beside prometheus.yml, and compose mounts it there (promtool checks the rules
    themselves: tests/deploy/test_prometheus.py)."""
    folder = ROOT / "deploy" / "prometheus"
    config = yaml.safe_load((folder / "prometheus.yml").read_text())
    assert [folder / name for name in config["rule_files"]] == [folder / "alerts.yml"]
    volumes = COMPOSE["services"]["prometheus"]["volumes"]
    assert "./prometheus/prometheus.yml:/etc/prometheus/prometheus.yml:ro" in volumes
    assert "./prometheus/alerts.yml:/etc/prometheus/alerts.yml:ro" in volumes


def test_alerting_rules_use_metrics_the_code_exports():
    rules = yaml.safe_load((ROOT / "deploy" / "prometheus" / "alerts.yml").read_text())
    exprs = [rule["expr"] for group in rules["groups"] for rule in group["rules"]]
    named = {name for expr in exprs for name in re.findall(r"\b(vpr_[a-z_]+)", expr)}
    exported = _exported_metrics()
    assert named and not (named - exported), f"unknown metrics: {sorted(named - exported)}"


def _exported_metrics() -> set[str]:
    from prometheus_client import REGISTRY

    import services.embedder.server  # noqa: F401  importing a tier registers its metrics
    import services.gateway.metrics  # noqa: F401
    import services.router.server  # noqa: F401
    import services.shard.server  # noqa: F401

    suffixes = {"counter": ("_total",), "histogram": ("_bucket", "_sum", "_count"), "gauge": ("",), "info": ("_info",)}
    return {family.name + suffix for family in REGISTRY.collect() for suffix in suffixes.get(family.type, ("",))}


def test_grafana_dashboard_queries_metrics_the_code_exports():
    import json

    exported = _exported_metrics()
    dashboard = json.loads((ROOT / "deploy" / "grafana" / "vpr-dashboard.json").read_text())
    queried = {
        name
        for panel in dashboard["panels"]
        for target in panel["targets"]
        for name in re.findall(r"\b(vpr_[a-z_]+)", target["expr"])
    }
    assert queried and not (queried - exported), f"unknown metrics: {sorted(queried - exported)}"


def _admitted(policies, pod: str, port: int) -> set[str]:
    """The pod names (app.kubernetes.io/name) that the policies let reach `pod` on `port`; "*" for anyone."""
    allowed = set()
    for policy in policies:
        if policy["spec"]["podSelector"].get("matchLabels", {}).get("app.kubernetes.io/name") != pod:
            continue
        for rule in policy["spec"].get("ingress", []):
            if not any(p["port"] == port for p in rule.get("ports", [])):
                continue
            sources = rule.get("from")
            if sources is None:
                allowed.add("*")
            for source in sources or ():
                allowed.add(source["podSelector"]["matchLabels"]["app.kubernetes.io/name"])
    return allowed


def test_network_policies_let_only_the_gateway_reach_routers_and_embedders():
    policies = [doc for _, doc in k8s_documents() if doc["kind"] == "NetworkPolicy"]
    assert any(p["spec"]["podSelector"] == {} and "ingress" not in p["spec"] for p in policies)  # deny by default
    assert _admitted(policies, "router", 50053) == {"gateway"}
    assert _admitted(policies, "embedder", 50051) == {"gateway", "gallery-build"}
    assert _admitted(policies, "shard", 50052) == {"router"}
    assert _admitted(policies, "gateway", 8080) == {"*"}
    assert _admitted(policies, "redis", 6379) == {"embedder", "gateway", "router", "shard"}  # caches, registry
    # every pod the policies name exists, under that name, in some manifest's pod template
    named = {
        doc["spec"]["template"]["metadata"]["labels"]["app.kubernetes.io/name"]
        for _, doc in k8s_documents()
        if doc["kind"] in ("Deployment", "StatefulSet", "Job")
    }
    for pod in ("router", "embedder", "shard", "gateway", "gallery-build", "redis"):
        assert pod in named


def test_prometheus_scrapes_the_gateway_with_the_metrics_token_it_is_given():
    config = yaml.safe_load((ROOT / "deploy" / "prometheus" / "prometheus.yml").read_text())
    jobs = {job["job_name"]: job for job in config["scrape_configs"]}
    gateway_jobs = [
        job
        for job in jobs.values()
        if any("gateway" in t for sc in job.get("static_configs", []) for t in sc["targets"])
        or any(r.get("regex") == "gateway" and r.get("action") == "keep" for r in job.get("relabel_configs", []))
    ]
    assert len(gateway_jobs) == 2  # compose and Kubernetes; the others never see the gateway
    for job in gateway_jobs:
        assert job["authorization"]["type"] == "Bearer" and job["authorization"]["credentials_file"], job["job_name"]
    [pods] = [job for name, job in jobs.items() if name == "vpr-kubernetes-pods"]
    assert {"action": "drop", "regex": "gateway"}.items() <= next(
        r for r in pods["relabel_configs"] if r.get("action") == "drop"
    ).items()
    gateway = COMPOSE["services"]["gateway"]["environment"]
    assert "VPR_METRICS_TOKEN" in gateway["VPR_GATEWAY_METRICS_TOKEN"]
    assert "VPR_METRICS_TOKEN" in COMPOSE["configs"]["gateway-metrics-token"]["content"]
    mounted = {c["target"] for c in COMPOSE["services"]["prometheus"]["configs"]}
    assert {job["authorization"]["credentials_file"] for job in gateway_jobs} <= mounted
    [container] = [c for name, c in containers() if name == "gateway.yaml"]
    assert "VPR_GATEWAY_METRICS_TOKEN" in env_names(container["env"])


SHIPPED_CONFIG = ROOT / "deploy" / "vpr.toml"


def vpr_processes():
    """(where, command, env, {mount point: ConfigMap or file}) of every process the vpr image runs in compose and
    Kubernetes."""
    for name, doc in k8s_documents():
        template = doc.get("spec", {}).get("template")
        for container in (template or {}).get("spec", {}).get("containers", []):
            if container["image"].startswith("vpr:"):
                volumes = {v["name"]: v for v in template["spec"].get("volumes", [])}
                mounts = {
                    m["mountPath"]: volumes[m["name"]].get("configMap", {}).get("name")
                    for m in container.get("volumeMounts", [])
                }
                yield f"k8s {name}", container["command"], container.get("env", []), mounts
    compose_configs = COMPOSE["configs"]
    for name, service in compose_services():
        mounts = {c["target"]: compose_configs[c["source"]].get("file") for c in service.get("configs", [])}
        yield f"compose {name}", service["command"], service.get("environment", {}), mounts


def test_every_process_reads_the_shipped_configuration_file():
    configmaps = {doc["metadata"]["name"]: doc for _, doc in k8s_documents() if doc["kind"] == "ConfigMap"}
    assert configmaps["vpr-config"]["data"]["vpr.toml"] == SHIPPED_CONFIG.read_text()  # the file, verbatim
    checked = 0
    for where, _, env, mounts in vpr_processes():
        values = {e["name"]: e.get("value") for e in env} if isinstance(env, list) else env
        config = Path(values.get("VPR_CONFIG", ""))
        assert config.name == "vpr.toml", f"{where}: VPR_CONFIG is {values.get('VPR_CONFIG')!r}"
        if where.startswith("k8s"):
            assert mounts.get(str(config.parent)) == "vpr-config", f"{where}: the ConfigMap is not at {config.parent}"
        else:
            assert (ROOT / "deploy" / mounts.get(str(config), "")).resolve() == SHIPPED_CONFIG, where
        checked += 1
    assert checked >= 12  # 5 k8s Deployments + the build Job, 6 compose services


def literal_env(env) -> dict[str, str]:
    """The values a manifest gives its process; compose's ${VAR:?...} stand for the operator's (16+ characters,
    as VPR_GATEWAY_METRICS_TOKEN needs), and Kubernetes Secret references are left out, as an unset Secret."""
    if isinstance(env, list):
        return {e["name"]: e["value"] for e in env if "value" in e}
    return {k: re.sub(r"\$\{[^}]*\}", "operator-value-0123456789", str(v)) for k, v in env.items()}


def test_the_shipped_file_configures_every_tier_as_deployed(monkeypatch):
    """deploy/vpr.toml holds no typo, no unknown section and no secret, and under the environment each
    manifest gives, every tier loads it: the shared descriptor spec is the file's everywhere."""
    from services.config import check_file
    from services.settings import load_settings

    file = check_file(SHIPPED_CONFIG)
    loaded = 0
    for where, command, env, _ in vpr_processes():
        if command[:2] != ["python", "-m"]:
            continue  # the CLI (the gallery build): its own test reads the file through `vpr --config`
        for name in [name for name in os.environ if name.startswith("VPR_")]:
            monkeypatch.delenv(name)
        for name, value in literal_env(env).items():
            monkeypatch.setenv(name, value)
        # the file VPR_CONFIG names there is this one (the test above)
        settings = load_settings(settings_for(command[2].split(".")[1].upper()), SHIPPED_CONFIG)
        for key, value in file.sections["descriptor"].items():
            if key in type(settings).model_fields:
                assert getattr(settings, key) == (tuple(value) if isinstance(value, list) else value), where
        loaded += 1
    assert loaded >= 10


# The Debian set-up installs with apt and may use bash; every other script runs on any POSIX sh.
DEBIAN_SETUP = {"install-browser.sh", "install-prometheus.sh", "install-docker.sh", "ensure-services.sh"}


def test_scripts_other_than_the_debian_setup_are_posix_sh():
    scripts = [ROOT / ".ci" / "run", *(p for p in (ROOT / "scripts").glob("*.sh") if p.name not in DEBIAN_SETUP)]
    scripts += (ROOT / "deploy").glob("*.sh")
    assert len(scripts) >= 3
    for script in scripts:
        text = script.read_text()
        assert text.startswith("#!/bin/sh\n"), script
        assert "pipefail" not in text and "[[" not in text and "function " not in text, script
        # dash is Debian's /bin/sh and close to POSIX: it must at least parse them (make runs
        # install-web-assets.sh with sh, so dash also runs it for real on every install)
        subprocess.run(["dash", "-n", str(script)], check=True)
    makefile = (ROOT / "Makefile").read_text()
    assert "\tsh scripts/install-web-assets.sh" in makefile
