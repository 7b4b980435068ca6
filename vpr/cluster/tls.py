"""Mutual TLS between the tiers: one CA, and a certificate and key per process.

Set VPR_TLS_CA_FILE, VPR_TLS_CERT_FILE and VPR_TLS_KEY_FILE (all three, or none) and every gRPC server
of the cluster serves TLS and refuses a client without a certificate the CA signed, while every client
(router to shards, gateway to embedders and routers, the CLI and SDK) presents its own and checks the
server's against the same CA. Without them, channels stay plaintext, as on one laptop. The names are
shared by every tier (services.settings reads them for the servers, so a bad one stops a tier at
start); the clients read them here, so a library caller needs nothing else.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import grpc

from vpr.errors import InputError

TLS_VARIABLES = ("VPR_TLS_CA_FILE", "VPR_TLS_CERT_FILE", "VPR_TLS_KEY_FILE")


@dataclass(frozen=True)
class MutualTls:
    ca: bytes
    cert: bytes
    key: bytes

    @classmethod
    def from_files(cls, ca: str | Path | None, cert: str | Path | None, key: str | Path | None) -> MutualTls | None:
        """None when no file is named; InputError naming the variable when only some are, or one is unreadable."""
        paths = dict(zip(TLS_VARIABLES, (ca, cert, key)))
        if not any(paths.values()):
            return None
        missing = [name for name, path in paths.items() if not path]
        if missing:
            raise InputError(f"mutual TLS needs all of {', '.join(TLS_VARIABLES)}; missing", field=missing[0])
        contents = []
        for name, path in paths.items():
            try:
                contents.append(Path(path).read_bytes())
            except OSError as error:
                raise InputError(f"cannot read {path}: {error.strerror}", field=name) from None
        return cls(*contents)

    @classmethod
    def from_env(cls) -> MutualTls | None:
        return cls.from_files(*(os.environ.get(name) for name in TLS_VARIABLES))

    def channel_credentials(self) -> grpc.ChannelCredentials:
        return grpc.ssl_channel_credentials(
            root_certificates=self.ca, private_key=self.key, certificate_chain=self.cert
        )

    def server_credentials(self) -> grpc.ServerCredentials:
        return grpc.ssl_server_credentials([(self.key, self.cert)], root_certificates=self.ca, require_client_auth=True)


def aio_channel(target: str, options: list[tuple]) -> grpc.aio.Channel:
    """A grpc.aio channel to `target`: mutual TLS when the environment names the files, else plaintext."""
    tls = MutualTls.from_env()
    if tls is None:
        return grpc.aio.insecure_channel(target, options=options)
    return grpc.aio.secure_channel(target, tls.channel_credentials(), options=options)


def blocking_channel(target: str, options: list[tuple]) -> grpc.Channel:
    tls = MutualTls.from_env()
    if tls is None:
        return grpc.insecure_channel(target, options=options)
    return grpc.secure_channel(target, tls.channel_credentials(), options=options)
