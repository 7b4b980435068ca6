"""One configuration file for every tier and the CLI: the file sets values, the environment overrides it, and
a typo, an unknown section, a bad value or a secret in it stops the process at start, naming key, section and
file. `vpr config show` prints the result with secrets masked."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from services.config import SETTINGS, check_file, effective_toml
from services.gateway.config import GatewaySettings
from services.router.config import RouterSettings
from services.settings import MASK, SECTIONS, SettingsError, load_settings
from services.shard.config import ShardSettings

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(autouse=True)
def clean_environment(monkeypatch):
    """Only the variables a test sets: none of the runner's VPR_* (VPR_CONFIG included) leaks in."""
    for name in [name for name in os.environ if name.startswith("VPR_")]:
        monkeypatch.delenv(name)


def config_file(tmp_path: Path, text: str, name: str = "vpr.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def without_vpr_environment(**env: str) -> dict[str, str]:
    return {**{k: v for k, v in os.environ.items() if not k.startswith("VPR_")}, **env}


def test_the_file_sets_a_tier_and_the_shared_descriptor(tmp_path):
    path = config_file(
        tmp_path,
        f'[descriptor]\nlong_sides = [128, 192]\nengine = "torch"\n'
        f'[shard]\nstore_root = "{tmp_path}"\ncity = "turin"\nwatch_interval_s = 3\n'
        "[router]\nrequest_deadline_s = 3.5\n",
    )
    shard = load_settings(ShardSettings, path)
    assert (shard.long_sides, shard.engine, shard.city, shard.watch_interval_s) == ((128, 192), "torch", "turin", 3.0)
    assert shard.store_root == tmp_path
    router = load_settings(RouterSettings, path)
    assert router.request_deadline_s == 3.5 and router.shard_deadline_s == 1.0  # unset keys keep their defaults


def test_the_environment_overrides_the_file_and_keywords_override_both(tmp_path, monkeypatch):
    path = config_file(tmp_path, "[descriptor]\nlong_sides = [128]\n[router]\nrequest_deadline_s = 3.5\nport = 7000\n")
    monkeypatch.setenv("VPR_ROUTER_REQUEST_DEADLINE_S", "4")
    monkeypatch.setenv("VPR_CONFIG", str(path))  # the file named by the environment, as in compose and k8s
    router = load_settings(RouterSettings)
    assert (router.request_deadline_s, router.port) == (4.0, 7000)
    assert load_settings(RouterSettings, request_deadline_s=5).request_deadline_s == 5.0
    monkeypatch.setenv("VPR_LONG_SIDES", "320,512")  # a shared field: its one environment name wins too
    shard = load_settings(ShardSettings, store_root=tmp_path, city="turin")
    assert shard.long_sides == (320, 512)


def test_a_typo_a_misplaced_key_and_an_unknown_section_name_key_section_and_file(tmp_path):
    path = config_file(
        tmp_path,
        f'[shard]\nstore_root = "{tmp_path}"\ncity = "turin"\nwatch_intervl_s = 3\nmodel_name = "lite0-gem"\n'
        "[shards]\nport = 1\n",
    )
    with pytest.raises(SettingsError) as raised:
        load_settings(ShardSettings, path)
    message = str(raised.value)
    assert message.startswith("invalid shard settings:")
    assert f"{path}: [shard] watch_intervl_s: unknown key" in message
    assert f"{path}: [shard] model_name: unknown key (it goes in [descriptor])" in message
    assert f"{path}: [shards]: unknown section" in message


def test_a_bad_value_in_the_file_names_the_key_and_one_in_the_environment_the_variable(tmp_path, monkeypatch):
    path = config_file(tmp_path, '[descriptor]\nengine = "tensorrt"\n[router]\nport = "x"\nhedge_window = 2\n')
    with pytest.raises(SettingsError) as raised:
        load_settings(RouterSettings, path)
    message = str(raised.value)
    assert f"{path}: [router] port: Input should be a valid integer" in message
    assert f"{path}: [router] hedge_window: Input should be greater than or equal to 4" in message
    assert "[descriptor]" not in message  # the router reads no descriptor: neither reads nor refuses it
    monkeypatch.setenv("VPR_ROUTER_PORT", "y")  # the environment set it, so the environment is named
    with pytest.raises(SettingsError, match="VPR_ROUTER_PORT: Input should be a valid integer"):
        load_settings(RouterSettings, path)


def test_a_tier_reads_its_own_sections_and_the_whole_file_check_catches_the_others(tmp_path):
    """No tier imports another (the import contracts), so a router cannot know a shard's keys; the CLI's check
    of the whole file (services.config, `vpr config show`) does."""
    path = config_file(tmp_path, "[router]\nport = 7000\n[shard]\nwatch_intervl_s = 3\n")
    assert load_settings(RouterSettings, path).port == 7000
    with pytest.raises(SettingsError, match=r"\[shard\] watch_intervl_s: unknown key"):
        check_file(path)


@pytest.mark.parametrize(
    "line, variable",
    [
        ('admin_password = "correct horse battery"', "VPR_GATEWAY_ADMIN_PASSWORD"),
        ('metrics_token = "0123456789abcdef0123"', "VPR_GATEWAY_METRICS_TOKEN"),
        ('database_url = "postgresql+psycopg://vpr:hunter2@db/vpr"', "VPR_GATEWAY_DATABASE_URL"),
        ('redis_url = "redis://:hunter2@redis:6379/0"', "VPR_GATEWAY_REDIS_URL"),
    ],
)
def test_a_secret_in_the_file_is_refused_for_the_environment(tmp_path, line, variable):
    path = config_file(tmp_path, f"[gateway]\n{line}\n")
    with pytest.raises(SettingsError) as raised:
        load_settings(GatewaySettings, path)
    key = line.split(" ")[0]
    assert f"{path}: [gateway] {key}: a secret never goes in a file; set {variable} in the environment" in str(
        raised.value
    )
    assert (
        "hunter2" not in str(raised.value)
        and "horse" not in str(raised.value)
        and "0123456789" not in str(raised.value)
    )


def test_urls_without_a_password_may_stay_in_the_file(tmp_path):
    path = config_file(
        tmp_path, '[gateway]\ndatabase_url = "sqlite:////data/gateway.db"\nredis_url = "redis://redis:6379/2"\n'
    )
    gateway = load_settings(GatewaySettings, path)
    assert (gateway.database_url, gateway.redis_url) == ("sqlite:////data/gateway.db", "redis://redis:6379/2")


def test_a_file_that_is_no_toml_or_missing_fails_naming_it(tmp_path):
    broken = config_file(tmp_path, "[router\nport = 1\n")
    with pytest.raises(SettingsError, match=f"{broken}: not valid TOML"):
        load_settings(RouterSettings, broken)
    with pytest.raises(SettingsError, match="cannot read the configuration file"):
        load_settings(RouterSettings, tmp_path / "missing.toml")
    stray = config_file(tmp_path, "port = 1\n", "stray.toml")
    with pytest.raises(SettingsError, match=f"{stray}: port: a key outside any section"):
        load_settings(RouterSettings, stray)


def test_every_section_has_its_settings_class():
    assert tuple(SETTINGS) == SECTIONS
    assert {cls.section for cls in SETTINGS.values()} == set(SECTIONS)


def test_show_prints_every_section_as_toml_that_reads_back(tmp_path, monkeypatch):
    path = config_file(tmp_path, "[descriptor]\nlong_sides = [128]\n[router]\nrequest_deadline_s = 3.5\n")
    monkeypatch.setenv("VPR_ROUTER_HEDGE_ENABLED", "false")
    shown = tomllib.loads(effective_toml(path))
    assert list(shown) == list(SECTIONS)
    assert shown["descriptor"]["long_sides"] == [128] and shown["router"]["request_deadline_s"] == 3.5
    assert shown["router"]["hedge_enabled"] is False
    # what it prints, fed back as a file, configures a tier the same way
    printed = config_file(tmp_path, effective_toml(path), "printed.toml")
    monkeypatch.delenv("VPR_ROUTER_HEDGE_ENABLED")
    assert load_settings(RouterSettings, printed) == load_settings(RouterSettings, path, hedge_enabled=False)


def test_vpr_config_show_masks_secrets_and_shows_the_environment_over_the_file(tmp_path):
    path = config_file(tmp_path, "[descriptor]\nlong_sides = [128]\n[gateway]\nsession_idle_s = 60.5\nport = 9000\n")
    secrets = {
        "VPR_GATEWAY_METRICS_TOKEN": "token-0123456789abcdef",
        "VPR_GATEWAY_ADMIN_USERNAME": "admin",
        "VPR_GATEWAY_ADMIN_PASSWORD": "password-0123456789",
        "VPR_GATEWAY_DATABASE_URL": "postgresql+psycopg://vpr:dbpassword42@db:5432/vpr",
    }
    done = subprocess.run(
        [sys.executable, "-m", "vpr.cli", "--config", str(path), "config", "show"],
        cwd=ROOT,
        env=without_vpr_environment(VPR_GATEWAY_SESSION_IDLE_S="99", **secrets),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    for secret in ("token-0123456789abcdef", "password-0123456789", "dbpassword42"):
        assert secret not in done.stdout
    shown = tomllib.loads(done.stdout)
    gateway = shown["gateway"]
    assert gateway["metrics_token"] == MASK and gateway["admin_password"] == MASK
    assert gateway["database_url"] == f"postgresql+psycopg://vpr:{MASK}@db:5432/vpr"
    assert (gateway["session_idle_s"], gateway["port"], gateway["admin_username"]) == (99.0, 9000, "admin")
    assert shown["descriptor"]["long_sides"] == [128] and "store_root" not in shown["shard"]
    assert "# store_root: required: set VPR_SHARD_STORE_ROOT" in done.stdout


def test_vpr_stops_at_a_typo_anywhere_in_the_file(tmp_path):
    path = config_file(tmp_path, "[embedder]\nthreds = 2\n")
    done = subprocess.run(
        [sys.executable, "-m", "vpr.cli", "gallery", "info"],
        cwd=ROOT,
        env=without_vpr_environment(VPR_CONFIG=str(path)),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 2 and f"{path}: [embedder] threds: unknown key" in done.stderr
    assert "Traceback" not in done.stderr


@pytest.mark.parametrize(
    "module, arguments, env, text, expected",
    [
        ("services.router", ["--config", "{path}"], {}, "[router]\nwatch_intervl_s = 1\n", "[router] watch_intervl_s"),
        ("services.shard", [], {"VPR_CONFIG": "{path}"}, '[descriptor]\nengine = "tensorrt"\n', "[descriptor] engine"),
        ("services.gateway", ["--config", "{path}"], {}, '[gateway]\nadmin_password = "0123456789ab"\n', "a secret"),
    ],
)
def test_a_tier_started_alone_with_a_bad_file_names_key_and_file_and_exits_2(
    tmp_path, module, arguments, env, text, expected
):
    path = config_file(tmp_path, text)
    done = subprocess.run(
        [sys.executable, "-m", module, *(a.format(path=path) for a in arguments)],
        cwd=ROOT,
        env=without_vpr_environment(**{k: v.format(path=path) for k, v in env.items()}),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 2, done.stderr
    assert f"{path}: " in done.stderr and expected in done.stderr and "Traceback" not in done.stderr
    assert done.stderr.startswith(f"invalid {module.split('.')[1]} settings:")


def test_the_readme_examples_are_valid_files(tmp_path):
    blocks = re.findall(r"```toml\n(.*?)```", (ROOT / "README.md").read_text(), re.S)
    assert blocks
    for number, block in enumerate(blocks):
        check_file(config_file(tmp_path, block, f"readme-{number}.toml"))


def test_the_tls_files_are_refused_in_the_file_for_the_environment_every_client_reads(tmp_path):
    path = config_file(tmp_path, '[tls]\ntls_ca_file = "/etc/vpr/ca.pem"\n[router]\ntls_cert_file = "c.pem"\n')
    with pytest.raises(SettingsError) as raised:
        load_settings(RouterSettings, path)
    message = str(raised.value)
    assert f"{path}: [tls] tls_ca_file: the TLS files come from the environment only: set VPR_TLS_CA_FILE" in message
    assert f"{path}: [router] tls_cert_file: unknown key (it goes in [tls])" in message


def test_an_error_never_echoes_a_secret(monkeypatch):
    monkeypatch.setenv("VPR_GATEWAY_DATABASE_URL", "oracle://vpr:hunter2@db/vpr")
    with pytest.raises(SettingsError) as raised:
        load_settings(GatewaySettings)
    message = str(raised.value)
    assert "VPR_GATEWAY_DATABASE_URL: database 'oracle' is not supported" in message and "hunter2" not in message


def test_the_launcher_refuses_a_file_no_tier_could_read_before_starting_any(tmp_path):
    path = config_file(tmp_path, "[routers]\nport = 1\n")
    done = subprocess.run(
        [sys.executable, "-m", "services.launch", "--config", str(path), "--state", str(tmp_path / "state")],
        cwd=ROOT,
        env=without_vpr_environment(),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 2 and f"{path}: [routers]: unknown section" in done.stderr
    assert not (tmp_path / "state").exists()  # no tier was started
