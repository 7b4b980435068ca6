"""The cluster seen from the CLI and the Python API: embed through embedder replicas, search through a router.

`RemoteEmbedder` has the interface the gallery store builds with (model_id, descriptor_dim,
embed_files, embed_pixels), so `vpr --embedder ADDRS gallery build ...` is the same build,
with the forward passes spread over the replicas: it keeps several requests in flight, so
adding replicas speeds it up.
"""

from __future__ import annotations

import asyncio
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from services.clients import BlockingEmbedderClient, RouterClient
from vpr.errors import InputError, NotFoundError
from vpr.search import (Prediction, QueryLocalFeatures, SearchOptions, needs_local_features, rerank_allowance_s,
                        until_complete)
from vpr.v1 import common_pb2, router_pb2
from vpr.wire import descriptors_to_proto, predictions_from_hits, rerank_to_proto

CHUNK_IMAGES = 8  # images per Embed call: small enough to interleave over replicas
# Queries per router request: one request's shard work must fit the router's per-shard deadline (1 s; the
# router slices re-ranked requests further and lets their deadlines grow, vpr.search.rerank_allowance_s).
ROUTER_BATCH = 16


class RemoteEmbedder:
    def __init__(self, addresses: str, in_flight: int = 4, timeout_s: float = 120.0):
        self.client = BlockingEmbedderClient(addresses, timeout_s=timeout_s)
        info = self.client.info()
        self.model_id, self.descriptor_dim = info.model_id, info.descriptor_dim
        self.long_sides = tuple(info.long_sides) or (info.input_long_side,)  # the replicas' scales
        self.in_flight = in_flight
        self.images_embedded = 0

    def _embed_chunks(self, chunks: list[list[bytes | np.ndarray]], names: list[list[str]], progress) -> np.ndarray:
        def one(index: int) -> np.ndarray:
            result = self.client.embed(chunks[index], names[index], expected_model_id=self.model_id)
            if progress:
                progress(len(chunks[index]))
            return result.descriptors
        with ThreadPoolExecutor(self.in_flight) as pool:
            parts = list(pool.map(one, range(len(chunks))))
        self.images_embedded += sum(len(c) for c in chunks)
        return np.concatenate(parts) if parts else np.zeros((0, self.descriptor_dim), np.float32)

    def embed_files(self, paths, progress=None) -> np.ndarray:
        paths = [str(p) for p in paths]
        chunks, names = [], []
        for start in range(0, len(paths), CHUNK_IMAGES):
            batch = paths[start:start + CHUNK_IMAGES]
            try:
                chunks.append([Path(p).read_bytes() for p in batch])
            except OSError as error:
                raise InputError(f"cannot read image: {error.strerror}", source=error.filename) from None
            names.append(batch)
        return self._embed_chunks(chunks, names, progress)

    def embed_with_local_features(self, images) -> tuple[np.ndarray, QueryLocalFeatures]:
        """Descriptors and the replicas' local features for re-ranking (queries: one chunk at a time)."""
        images = list(images)
        descriptors, features, settings_id = [], [], ""
        for start in range(0, len(images), CHUNK_IMAGES):
            chunk = images[start:start + CHUNK_IMAGES]
            result = self.client.embed(chunk, [f"image {start + j}" for j in range(len(chunk))],
                                       expected_model_id=self.model_id, local_features=True)
            descriptors.append(result.descriptors)
            features.extend(result.local.features)
            settings_id = result.local.settings_id
        self.images_embedded += len(images)
        return np.concatenate(descriptors), QueryLocalFeatures(features, settings_id)

    def embed_pixels(self, images, progress=None) -> np.ndarray:
        images = list(images)
        chunks = [images[i:i + CHUNK_IMAGES] for i in range(0, len(images), CHUNK_IMAGES)]
        return self._embed_chunks(chunks, [[f"image {i + j}" for j in range(len(c))] for i, c in
                                           zip(range(0, len(images), CHUNK_IMAGES), chunks)], progress)

    def close(self) -> None:
        self.client.close()

    def __enter__(self) -> RemoteEmbedder:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def search_request(descriptors: np.ndarray, model_id: str, options: SearchOptions,
                   local: QueryLocalFeatures | None = None) -> router_pb2.RouterSearchRequest:
    request = router_pb2.RouterSearchRequest(queries=descriptors_to_proto(descriptors, model_id), k=options.k,
                                             cities=list(options.cities), precision=options.precision)
    if needs_local_features(options, local, len(descriptors)):
        request.rerank.CopyFrom(rerank_to_proto(local, options.rerank_k))
    if options.geo_filter:
        (lat, lng), radius_m = options.geo_filter
        request.circle.CopyFrom(common_pb2.GeoCircle(lat=lat, lng=lng, radius_m=radius_m))
    return request


class ClusterSearcher:
    """Same interface as vpr.search.LocalSearcher, answered by a router, `ROUTER_BATCH` queries per request.

    `retry_delays_s` (evaluations) asks again for a batch some city did not answer; `incomplete_queries`
    counts the queries still without every city's answer after that. `last_coverage`: the last batch's."""

    def __init__(self, router_address: str, embedder: RemoteEmbedder, timeout_s: float = 5.0,
                 retry_delays_s: tuple[float, ...] = ()):
        self.router_address, self.embedder, self.timeout_s = router_address, embedder, timeout_s
        self.retry_delays_s = retry_delays_s
        self.last_coverage: router_pb2.Coverage | None = None
        self.incomplete_queries = 0

    def search_descriptors(self, descriptors: np.ndarray, options: SearchOptions,
                           local: QueryLocalFeatures | None = None) -> list[list[Prediction]]:
        needs_local_features(options, local, len(descriptors))
        results = []
        for start in range(0, len(descriptors), ROUTER_BATCH):
            end = min(start + ROUTER_BATCH, len(descriptors))
            part = QueryLocalFeatures(local.features[start:end], local.settings_id) if local else None
            request = search_request(descriptors[start:end], self.embedder.model_id, options, part)
            response, complete = until_complete(lambda: asyncio.run(self._search(request)),
                                                lambda answer: not answer.coverage.failed, self.retry_delays_s)
            self.last_coverage = response.coverage
            self.incomplete_queries += 0 if complete else end - start
            results.extend(predictions_from_hits(list(result.hits)) for result in response.results)
        return results

    async def _search(self, request: router_pb2.RouterSearchRequest) -> router_pb2.RouterSearchResponse:
        timeout_s = self.timeout_s + rerank_allowance_s(request.queries.count, request.HasField("rerank"))
        async with RouterClient(self.router_address, timeout_s=timeout_s) as router:
            return await router.search(request)


def _city_shards(router_address: str, city: str) -> list[router_pb2.ShardStatus]:
    async def replicas() -> list[router_pb2.ShardStatus]:
        async with RouterClient(router_address, timeout_s=5.0) as router:
            return [s for s in (await router.list_shards()).shards if s.city == city]
    return asyncio.run(replicas())


def wait_for_local_features(router_address: str, city: str, timeout_s: float = 3600.0, progress=None) -> bool:
    """Block until every replica of `city` that prepares gallery local features (VPR_SHARD_RERANK_PREPARE)
    has them all cached for the version it serves; `progress(n)` hears of the least-advanced replica's
    new items. False at once when none prepares (re-ranked searches then extract what they miss, and can
    miss the router's deadline while they do). Re-ranked evaluations wait here, so that their figures
    are those of a warmed-up cluster."""
    deadline, shown = time.monotonic() + timeout_s, 0
    while True:
        preparing = [s for s in _city_shards(router_address, city) if s.local_features_preparing]
        if not preparing:
            return False
        ready = min(min(s.local_features_ready, s.count) for s in preparing)
        if progress and ready > shown:
            progress(ready - shown)
            shown = ready
        if all(s.local_features_ready >= s.count for s in preparing):
            return True
        if time.monotonic() > deadline:
            raise TimeoutError(f"{city}: gallery local features still being extracted after {timeout_s:.0f}s "
                               f"({ready} of {preparing[0].count} items)")
        time.sleep(1.0)


def wait_for_version(router_address: str, city: str, version: str, timeout_s: float = 60.0) -> list[str]:
    """Block until every registered replica of `city` reports `version`; returns their addresses."""
    deadline = time.monotonic() + timeout_s
    while True:
        shards = _city_shards(router_address, city)
        if not shards:  # a new city: its shard may still be starting or registering
            if time.monotonic() > deadline:
                raise NotFoundError(f"the router knows no shard of city {city!r} after {timeout_s:.0f}s: start one "
                                    f"(python -m services.shard with VPR_SHARD_CITY={city})", field="city")
            time.sleep(0.5)
            continue
        if all(s.gallery_version == version for s in shards):
            return [s.address for s in shards]
        if time.monotonic() > deadline:
            behind = ", ".join(f"{s.address}={s.gallery_version or '?'}" for s in shards if s.gallery_version != version)
            raise TimeoutError(f"{city} replicas still not on {version} after {timeout_s:.0f}s: {behind}")
        time.sleep(0.5)
