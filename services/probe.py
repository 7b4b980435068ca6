"""Is a gRPC tier serving? `python -m services.probe HOST:PORT` exits 0 when the tier there answers
grpc.health.v1 with SERVING within a second, else 1: the containers' health check
(deploy/docker-compose.yml). services/launch.py waits on the same check."""

from __future__ import annotations

import sys

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc

from vpr.cluster.tls import blocking_channel


def is_serving(channel: grpc.Channel, timeout_s: float = 1.0) -> bool:
    try:
        reply = health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(), timeout=timeout_s)
    except grpc.RpcError:
        return False
    return reply.status == health_pb2.HealthCheckResponse.SERVING


def main(argv: list[str] | None = None) -> int:
    [address] = sys.argv[1:] if argv is None else argv
    with blocking_channel(address, []) as channel:  # mutual TLS too, when VPR_TLS_* name the files
        return 0 if is_serving(channel) else 1


if __name__ == "__main__":
    sys.exit(main())
