"""Client wrappers for the gRPC tiers: one class per dependency, one method per rpc, a deadline on every call.

    embedder = EmbedderClient(settings.embedder_addr)                         # gateway (grpc.aio)
    descriptors, model_id, exif_gps = await embedder.embed(images, names, expected_model_id=gallery_model_id)

    with BlockingEmbedderClient("127.0.0.1:50051,127.0.0.1:50052") as embedder:   # CLI, gallery builds
        result = embedder.embed([jpeg_bytes], names=["q.jpg"])

Replicas: a comma list of addresses balances over them (vpr.cluster.channels).

Errors are grpc.aio.AioRpcError (grpc.RpcError for the blocking client) with the server's status code;
RESOURCE_EXHAUSTED carrying a `retry-after-ms` trailer (the embedder's queue is full) is retried after
that delay, a bounded number of times and never past the call's deadline.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Sequence
from typing import NamedTuple

import grpc
import numpy as np

from vpr.cluster.channels import (
    DEFAULT_MAX_MESSAGE_BYTES,
    balanced_channel_options,
    channel_target,
    reconnect_options,
    retry_after_s,
)
from vpr.cluster.request_id import outgoing_metadata
from vpr.cluster.tls import aio_channel, blocking_channel
from vpr.errors import ModelMismatchError
from vpr.search import QueryLocalFeatures
from vpr.v1 import embedder_pb2, embedder_pb2_grpc, router_pb2, router_pb2_grpc, shard_pb2, shard_pb2_grpc
from vpr.wire import descriptors_from_proto, local_features_from_proto

DEFAULT_TIMEOUT_S = 30.0
DEFAULT_MAX_RETRIES = 3
EMBEDDER_SERVICE = "vpr.v1.Embedder"


# -- embedder -----------------------------------------------------------------------------------------
class Embedding(NamedTuple):
    descriptors: np.ndarray  # (N, D) float32, L2-normalised, in request order
    model_id: str
    exif_gps: list[tuple[float, float] | None]  # (lat, lng) from each file's EXIF, when present
    local: QueryLocalFeatures | None = None  # when asked for (local_features=True), for re-ranking


def embed_request(
    images: Sequence[bytes | np.ndarray],
    names: Sequence[str] | None,
    expected_model_id: str | None,
    local_features: bool = False,
) -> embedder_pb2.EmbedRequest:
    if names is not None and len(names) != len(images):
        raise ValueError(f"{len(names)} names for {len(images)} images")
    inputs = []
    for index, image in enumerate(images):
        name = names[index] if names is not None else ""
        if isinstance(image, (bytes, bytearray, memoryview)):
            inputs.append(embedder_pb2.ImageInput(encoded=bytes(image), name=name))
        elif isinstance(image, np.ndarray) and image.dtype == np.uint8 and image.ndim == 3 and image.shape[2] == 3:
            pixels = np.ascontiguousarray(image)
            inputs.append(
                embedder_pb2.ImageInput(
                    name=name,
                    pixels=embedder_pb2.PixelTensor(
                        data=pixels.tobytes(), height=pixels.shape[0], width=pixels.shape[1]
                    ),
                )
            )
        else:
            got = f"{image.dtype} {image.shape}" if isinstance(image, np.ndarray) else type(image).__name__
            raise ValueError(f"images[{index}]: expected encoded bytes or an H×W×3 uint8 array, got {got}")
    return embedder_pb2.EmbedRequest(
        images=inputs, expected_model_id=expected_model_id or "", local_features=local_features
    )


def embedding_from_response(response: embedder_pb2.EmbedResponse, expected_model_id: str | None) -> Embedding:
    batch = response.descriptors
    if expected_model_id and batch.model_id != expected_model_id:
        raise ModelMismatchError(
            f"embedder answered with model {batch.model_id}, expected {expected_model_id}", field="model_id"
        )
    gps = [(e.lat, e.lng) if e.present else None for e in response.exif_gps]
    local = local_features_from_proto(response.local_features) if response.HasField("local_features") else None
    return Embedding(descriptors_from_proto(batch), batch.model_id, gps, local)


class BlockingEmbedderClient:
    """Blocking client (gallery builds, CLI). Thread-safe: one channel, many threads may call it."""

    def __init__(
        self,
        addresses: str | Sequence[str],
        *,
        timeout_s: float = DEFAULT_TIMEOUT_S,
        max_retries: int = DEFAULT_MAX_RETRIES,
        max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
    ):
        self.target = channel_target(addresses)
        self.timeout_s, self.max_retries = timeout_s, max_retries
        options = balanced_channel_options(EMBEDDER_SERVICE, max_message_bytes)
        self.channel = blocking_channel(self.target, options)
        self.stub = embedder_pb2_grpc.EmbedderStub(self.channel)

    def embed(
        self,
        images: Sequence[bytes | np.ndarray],
        names: Sequence[str] | None = None,
        expected_model_id: str | None = None,
        *,
        timeout_s: float | None = None,
        local_features: bool = False,
    ) -> Embedding:
        request = embed_request(images, names, expected_model_id, local_features)
        response = self._call(self.stub.Embed, request, timeout_s)
        return embedding_from_response(response, expected_model_id)

    def info(self, *, timeout_s: float | None = None) -> embedder_pb2.EmbedderInfo:
        return self._call(self.stub.Info, embedder_pb2.EmbedderInfoRequest(), timeout_s)

    def _call(self, method, request, timeout_s: float | None):
        deadline = time.monotonic() + (self.timeout_s if timeout_s is None else timeout_s)
        metadata = outgoing_metadata()
        for attempt in range(self.max_retries + 1):
            try:
                return method(request, timeout=max(0.0, deadline - time.monotonic()), metadata=metadata)
            except grpc.RpcError as error:
                delay = retry_after_s(error)
                if delay is None or attempt == self.max_retries or time.monotonic() + delay >= deadline:
                    raise
                time.sleep(delay)

    def close(self) -> None:
        self.channel.close()

    def __enter__(self) -> BlockingEmbedderClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# -- grpc.aio clients: embedder, shard, router --------------------------------------------------------------
SHARD_SERVICE = "vpr.v1.Shard"
ROUTER_SERVICE = "vpr.v1.Router"


class _AsyncClient:
    """grpc.aio channel over one address or several replicas (see the module docstring), and the stub of
    `stub_class` over it. Create it in its loop. `timeout_s` defaults to the class's `default_timeout_s`."""

    service_name = ""
    stub_class: type = object
    default_timeout_s = DEFAULT_TIMEOUT_S

    def __init__(
        self,
        addresses: str | Sequence[str],
        *,
        timeout_s: float | None = None,
        max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
        max_reconnect_backoff_s: float | None = None,
    ):
        self.address = addresses if isinstance(addresses, str) else ",".join(addresses)
        self.target = channel_target(addresses)
        self.timeout_s = self.default_timeout_s if timeout_s is None else timeout_s
        options = balanced_channel_options(self.service_name, max_message_bytes)
        if max_reconnect_backoff_s is not None:
            options += reconnect_options(max_reconnect_backoff_s)
        self.channel = aio_channel(self.target, options)
        self.stub = self.stub_class(self.channel)

    def _timeout(self, timeout_s: float | None) -> float:
        return self.timeout_s if timeout_s is None else timeout_s

    async def close(self, grace_s: float | None = None) -> None:
        """Close the channel; with `grace_s`, calls in flight get that long to finish first."""
        await self.channel.close(grace_s)

    async def __aenter__(self):
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()


class EmbedderClient(_AsyncClient):
    """grpc.aio client (the gateway). Create it inside the event loop that will use it."""

    service_name = EMBEDDER_SERVICE
    stub_class = embedder_pb2_grpc.EmbedderStub

    def __init__(
        self,
        addresses: str | Sequence[str],
        *,
        timeout_s: float = DEFAULT_TIMEOUT_S,
        max_retries: int = DEFAULT_MAX_RETRIES,
        max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
    ):
        super().__init__(addresses, timeout_s=timeout_s, max_message_bytes=max_message_bytes)
        self.max_retries = max_retries

    async def embed(
        self,
        images: Sequence[bytes | np.ndarray],
        names: Sequence[str] | None = None,
        expected_model_id: str | None = None,
        *,
        timeout_s: float | None = None,
        local_features: bool = False,
    ) -> Embedding:
        request = embed_request(images, names, expected_model_id, local_features)
        response = await self._call(self.stub.Embed, request, timeout_s)
        return embedding_from_response(response, expected_model_id)

    async def info(self, *, timeout_s: float | None = None) -> embedder_pb2.EmbedderInfo:
        return await self._call(self.stub.Info, embedder_pb2.EmbedderInfoRequest(), timeout_s)

    async def _call(self, method, request, timeout_s: float | None):
        deadline = time.monotonic() + self._timeout(timeout_s)
        metadata = outgoing_metadata()
        for attempt in range(self.max_retries + 1):
            try:
                return await method(request, timeout=max(0.0, deadline - time.monotonic()), metadata=metadata)
            except grpc.aio.AioRpcError as error:
                delay = retry_after_s(error)
                if delay is None or attempt == self.max_retries or time.monotonic() + delay >= deadline:
                    raise
                await asyncio.sleep(delay)


class ShardClient(_AsyncClient):
    """vpr.v1.Shard (grpc.aio). The router keeps one per replica, so that it picks, fails over and hedges itself."""

    service_name = SHARD_SERVICE
    stub_class = shard_pb2_grpc.ShardStub
    default_timeout_s = 2.0

    async def search(
        self, request: shard_pb2.ShardSearchRequest, *, timeout_s: float | None = None
    ) -> shard_pb2.ShardSearchResponse:
        return await self.stub.Search(request, timeout=self._timeout(timeout_s), metadata=outgoing_metadata())

    async def info(self, *, timeout_s: float | None = None) -> shard_pb2.ShardInfo:
        return await self.stub.Info(
            shard_pb2.ShardInfoRequest(), timeout=self._timeout(timeout_s), metadata=outgoing_metadata()
        )

    async def reload(self, version: str = "", *, timeout_s: float | None = None) -> shard_pb2.ShardInfo:
        """Load `version` (the published one when empty) and swap it in; a large index takes a while to load."""
        return await self.stub.Reload(
            shard_pb2.ReloadRequest(version=version), timeout=self._timeout(timeout_s), metadata=outgoing_metadata()
        )


class RouterClient(_AsyncClient):
    """vpr.v1.Router (grpc.aio), for the gateway: router replicas are interchangeable, so a comma list balances."""

    service_name = ROUTER_SERVICE
    stub_class = router_pb2_grpc.RouterStub
    default_timeout_s = 3.0

    async def search(
        self, request: router_pb2.RouterSearchRequest, *, timeout_s: float | None = None
    ) -> router_pb2.RouterSearchResponse:
        """The router spends at most this deadline on the shards (less a margin), then answers with coverage."""
        return await self.stub.Search(request, timeout=self._timeout(timeout_s), metadata=outgoing_metadata())

    async def search_frame(
        self, request: router_pb2.SequenceFrameRequest, *, timeout_s: float | None = None
    ) -> router_pb2.SequenceFrameResponse:
        """One frame of an online sequence (the router holds the sequence's frames: send them all to one)."""
        return await self.stub.SearchFrame(request, timeout=self._timeout(timeout_s), metadata=outgoing_metadata())

    async def list_shards(self, *, timeout_s: float | None = None) -> router_pb2.ListShardsResponse:
        return await self.stub.ListShards(
            router_pb2.ListShardsRequest(), timeout=self._timeout(timeout_s), metadata=outgoing_metadata()
        )
