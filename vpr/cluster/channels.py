"""gRPC channels over one address or several replicas, and the server's retry-after push-back.

Several comma-separated `host:port` addresses become one channel with gRPC's own round_robin policy
and client-side health checking, so calls spread over the replicas that report SERVING (a replica
still loading its model gets nothing). A single address is handed to gRPC's DNS resolver unchanged:
a name with several A records (a headless Kubernetes Service) is balanced the same way, and
re-resolved as replicas come and go.
"""

from __future__ import annotations

import ipaddress
import json
import socket
from collections.abc import Sequence

import grpc
from google.rpc import error_details_pb2
from grpc_status import rpc_status

RETRY_AFTER_KEY = "retry-after-ms"  # trailing metadata of a RESOURCE_EXHAUSTED that may be retried
DEFAULT_MAX_MESSAGE_BYTES = 64 * 1024 * 1024  # matches ServiceSettings.max_message_bytes


def _split_host_port(address: str) -> tuple[str, str]:
    address = address.strip()
    if address.startswith("["):  # [::1]:50051
        host, _, port = address[1:].partition("]:")
    else:
        host, _, port = address.rpartition(":")
    if not host or not port.isdigit():
        raise ValueError(f"embedder address {address!r} is not host:port")
    return host, port


def _resolve(host: str, port: str) -> ipaddress.IPv4Address | ipaddress.IPv6Address:
    try:
        return ipaddress.ip_address(host)
    except ValueError:
        infos = socket.getaddrinfo(host, int(port), type=socket.SOCK_STREAM)
        addresses = [ipaddress.ip_address(info[4][0]) for info in infos]
        return next((a for a in addresses if a.version == 4), addresses[0])


def channel_target(addresses: str | Sequence[str]) -> str:
    """gRPC target for one address (as given) or several ("ipv4:10.0.0.1:50051,10.0.0.2:50051").

    Several host names are resolved once, here: for replicas whose addresses change, give one DNS name.
    """
    parts = [a.strip() for a in (addresses.split(",") if isinstance(addresses, str) else addresses) if a.strip()]
    if not parts:
        raise ValueError("no embedder address given (expected host:port[,host:port...])")
    if len(parts) == 1:
        _split_host_port(parts[0])
        return parts[0]
    resolved = [(_resolve(host, port), port) for host, port in map(_split_host_port, parts)]
    versions = {ip.version for ip, _ in resolved}
    if versions == {4}:
        return "ipv4:" + ",".join(f"{ip}:{port}" for ip, port in resolved)
    if versions == {6}:
        return "ipv6:" + ",".join(f"[{ip}]:{port}" for ip, port in resolved)
    raise ValueError(f"cannot balance over a mix of IPv4 and IPv6 addresses: {', '.join(parts)}")


# Every rpc behind a balanced channel is idempotent (embed, search, info), so a call that a replica could
# not answer (UNAVAILABLE: it died mid-call, or was gone before the balancer knew) is retried by gRPC
# itself, on the next replica round_robin picks, within the caller's deadline.
RETRY_POLICY = {
    "maxAttempts": 3,
    "initialBackoff": "0.05s",
    "maxBackoff": "0.5s",
    "backoffMultiplier": 2,
    "retryableStatusCodes": ["UNAVAILABLE"],
}


def balanced_channel_options(service_name: str, max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES) -> list[tuple]:
    """round_robin over the target's addresses, skipping replicas not SERVING `service_name`, retrying
    UNAVAILABLE on another replica (RETRY_POLICY)."""
    service_config = {
        "loadBalancingConfig": [{"round_robin": {}}],
        # route only to replicas whose grpc.health.v1 status for the service is SERVING
        "healthCheckConfig": {"serviceName": service_name},
        "methodConfig": [{"name": [{}], "retryPolicy": RETRY_POLICY}],
    }
    return [
        ("grpc.service_config", json.dumps(service_config)),
        ("grpc.max_send_message_length", max_message_bytes),
        ("grpc.max_receive_message_length", max_message_bytes),
    ]


def retry_after_s(error: grpc.RpcError) -> float | None:
    """The server's retry-after delay when it pushed back for load; None for anything not to retry."""
    if error.code() != grpc.StatusCode.RESOURCE_EXHAUSTED:
        return None  # (a too-large message is also RESOURCE_EXHAUSTED, but has no trailer: not retried)
    for key, value in error.trailing_metadata() or ():
        if key == RETRY_AFTER_KEY:
            try:
                return max(0.0, int(value) / 1000.0)
            except ValueError:
                return None
    return None


def reconnect_options(max_reconnect_backoff_s: float) -> list[tuple[str, int]]:
    """A short redial backoff: gRPC's default grows to 120 s, far too long for a router waiting on a restarted shard."""
    backoff_ms = max(1, int(max_reconnect_backoff_s * 1000))
    return [
        ("grpc.initial_reconnect_backoff_ms", min(100, backoff_ms)),
        ("grpc.min_reconnect_backoff_ms", min(100, backoff_ms)),
        ("grpc.max_reconnect_backoff_ms", backoff_ms),
    ]


def error_field(error: grpc.RpcError) -> str | None:
    """The request field a refusal names, from its google.rpc.BadRequest details (services.runtime.abort)."""
    status = rpc_status.from_call(error)
    for detail in status.details if status is not None else ():
        if detail.Is(error_details_pb2.BadRequest.DESCRIPTOR):
            bad_request = error_details_pb2.BadRequest()
            detail.Unpack(bad_request)
            for violation in bad_request.field_violations:
                return violation.field
    return None
