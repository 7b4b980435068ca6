"""Mutual TLS between the tiers (vpr.cluster.tls): certificates made here with openssl, a shard and a router
serving TLS that requires a client certificate of the cluster's CA."""

from __future__ import annotations

import json
import subprocess

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from services.router.config import RouterSettings
from services.settings import SettingsError, load_settings
from services.shard.config import ShardSettings
from tests.support.cluster import publish, random_city, router_request, unit_rows
from vpr.cluster.clients import RouterClient
from vpr.gallery.store import GalleryStore


def _openssl(*arguments: str) -> None:
    subprocess.run(["openssl", *arguments], check=True, capture_output=True)


def make_ca(folder, name: str):
    key, cert = folder / f"{name}-ca.key", folder / f"{name}-ca.pem"
    _openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "2", "-subj", f"/CN={name} CA",
             "-keyout", str(key), "-out", str(cert))  # fmt: skip
    return key, cert


def make_cert(folder, ca, name: str):
    """A certificate for 127.0.0.1 signed by `ca`: every tier here uses one for serving and calling."""
    ca_key, ca_cert = ca
    key, request, cert = folder / f"{name}.key", folder / f"{name}.csr", folder / f"{name}.pem"
    extensions = folder / f"{name}.ext"
    extensions.write_text("subjectAltName=IP:127.0.0.1,DNS:localhost\nextendedKeyUsage=serverAuth,clientAuth\n")
    _openssl("req", "-newkey", "rsa:2048", "-nodes", "-subj", f"/CN={name}", "-keyout", str(key), "-out", str(request))
    _openssl("x509", "-req", "-in", str(request), "-CA", str(ca_cert), "-CAkey", str(ca_key), "-CAcreateserial",
             "-days", "2", "-extfile", str(extensions), "-out", str(cert))  # fmt: skip
    return key, cert


def use(monkeypatch, ca_cert, identity) -> None:
    key, cert = identity
    monkeypatch.setenv("VPR_TLS_CA_FILE", str(ca_cert))
    monkeypatch.setenv("VPR_TLS_CERT_FILE", str(cert))
    monkeypatch.setenv("VPR_TLS_KEY_FILE", str(key))


@pytest.fixture
def certificates(tmp_path):
    ca = make_ca(tmp_path, "cluster")
    rogue = make_ca(tmp_path, "rogue")
    return {
        "ca": ca[1],
        "tier": make_cert(tmp_path, ca, "tier"),
        "rogue_ca": rogue[1],
        "rogue": make_cert(tmp_path, rogue, "intruder"),
    }


def test_tiers_talk_over_mutual_tls_and_refuse_clients_without_the_cluster_cert(
    loop, tmp_path, monkeypatch, certificates
):
    store = GalleryStore(tmp_path / "store")
    publish(store, "turin", *random_city(np.random.default_rng(3), "turin", 50))
    use(monkeypatch, certificates["ca"], certificates["tier"])
    shard, shard_address = loop.start_shard(
        load_settings(ShardSettings, verify_model=False, store_root=store.root, city="turin", watch_interval_s=0)
    )
    shards_file = tmp_path / "shards.json"
    shards_file.write_text(json.dumps({"shards": [{"city": "turin", "addresses": [shard_address]}]}))
    router, router_address = loop.start_router(load_settings(RouterSettings, shards_file=shards_file, grace_s=0))
    request = router_request(unit_rows(np.random.default_rng(4), 2), 3)

    async def search():
        async with RouterClient(router_address, timeout_s=5) as client:
            return await client.search(request)

    try:
        answer = loop.run(search())  # router -> shard and this client -> router, both mutual TLS
        assert list(answer.coverage.answered) == ["turin"] and all(len(hits.hits) == 3 for hits in answer.results)
        for variable in ("VPR_TLS_CA_FILE", "VPR_TLS_CERT_FILE", "VPR_TLS_KEY_FILE"):
            monkeypatch.delenv(variable)
        with pytest.raises(grpc.aio.AioRpcError) as plaintext:
            loop.run(search())
        assert plaintext.value.code() == grpc.StatusCode.UNAVAILABLE
        use(monkeypatch, certificates["ca"], certificates["rogue"])  # trusts the server, but a foreign cert
        with pytest.raises(grpc.aio.AioRpcError) as foreign:
            loop.run(search())
        assert foreign.value.code() == grpc.StatusCode.UNAVAILABLE
        use(monkeypatch, certificates["rogue_ca"], certificates["rogue"])  # does not trust the server either
        with pytest.raises(grpc.aio.AioRpcError) as untrusting:
            loop.run(search())
        assert untrusting.value.code() == grpc.StatusCode.UNAVAILABLE
    finally:
        loop.run(router.stop(0))
        loop.run(shard.stop(0))


def test_a_partial_tls_setting_stops_the_tier_naming_the_variable(tmp_path, monkeypatch, certificates):
    monkeypatch.setenv("VPR_TLS_CA_FILE", str(certificates["ca"]))
    with pytest.raises(SettingsError, match="VPR_TLS_CERT_FILE"):
        load_settings(RouterSettings, shards_file=tmp_path / "none.json")
    use(monkeypatch, certificates["ca"], (tmp_path / "missing.key", certificates["tier"][1]))
    with pytest.raises(SettingsError, match="VPR_TLS_KEY_FILE.*missing.key"):
        load_settings(RouterSettings, shards_file=tmp_path / "none.json")


def test_probes_reach_a_plaintext_health_port_that_serves_health_alone(loop, tmp_path, monkeypatch, certificates):
    """A kubelet's gRPC probe presents no client certificate: under mutual TLS it reaches the tier through
    VPR_<TIER>_HEALTH_PORT, which answers grpc.health.v1 in plaintext, states what the tier's own port
    states, and serves no other service."""
    use(monkeypatch, certificates["ca"], certificates["tier"])
    shards_file = tmp_path / "shards.json"
    shards_file.write_text(json.dumps({"shards": []}))
    router, _ = loop.start_router(load_settings(RouterSettings, shards_file=shards_file, grace_s=0, health_port=0))
    probe_address = f"127.0.0.1:{router.health_port}"

    async def probe(service: str = ""):
        async with grpc.aio.insecure_channel(probe_address) as channel:
            stub = health_pb2_grpc.HealthStub(channel)
            return (await stub.Check(health_pb2.HealthCheckRequest(service=service), timeout=5)).status

    async def search_in_plaintext():
        async with RouterClient(probe_address, timeout_s=5) as client:
            return await client.search(router_request(unit_rows(np.random.default_rng(4), 1), 3))

    try:
        assert loop.run(probe()) == health_pb2.HealthCheckResponse.SERVING
        assert loop.run(probe("vpr.v1.Router")) == health_pb2.HealthCheckResponse.SERVING
        for variable in ("VPR_TLS_CA_FILE", "VPR_TLS_CERT_FILE", "VPR_TLS_KEY_FILE"):
            monkeypatch.delenv(variable)
        with pytest.raises(grpc.aio.AioRpcError) as searched:
            loop.run(search_in_plaintext())
        assert searched.value.code() == grpc.StatusCode.UNIMPLEMENTED
        loop.run(router.set_serving(False))
        assert loop.run(probe()) == health_pb2.HealthCheckResponse.NOT_SERVING
    finally:
        loop.run(router.stop(0))
