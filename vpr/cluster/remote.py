"""The cluster seen from the CLI and the Python API: embed through embedder replicas, search through a router.

`RemoteEmbedder` has the interface the gallery store builds with (model_id, descriptor_dim,
embed_files, embed_pixels), so `vpr --embedder ADDRS gallery build ...` is the same build,
with the forward passes spread over the replicas: it keeps several chunks in flight, so
adding replicas speeds it up. `ClusterSearcher` has vpr.search.LocalSearcher's interface.
"""

from __future__ import annotations

import asyncio
import threading
import time
from collections.abc import Coroutine, Sequence
from pathlib import Path

import numpy as np

from vpr.calibration import calibration_for
from vpr.cluster.clients import EmbedderClient, Embedding, RouterClient
from vpr.cluster.embedding import embed_in_chunks
from vpr.cluster.requests import deadline_s, search_request
from vpr.errors import InputError, NotFoundError
from vpr.search import (
    Prediction,
    QueryLocalFeatures,
    SearchOptions,
    check_views,
    needs_local_features,
    until_complete,
)
from vpr.v1 import router_pb2
from vpr.voting import equal_runs
from vpr.wire import predictions_from_hits

# Queries per router request: one request's shard work must fit the router's per-shard deadline (the
# router slices re-ranked requests further and lets their deadlines grow, vpr.cluster.requests.deadline_s).
ROUTER_BATCH = 16


class _LoopThread:
    """An event loop in a daemon thread: blocking callers run grpc.aio calls on it, so that one channel
    (and its connections to every replica) serves all of a RemoteEmbedder's calls."""

    def __init__(self):
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, name="vpr cluster client", daemon=True)
        self.thread.start()

    def run(self, coroutine: Coroutine):
        return asyncio.run_coroutine_threadsafe(coroutine, self.loop).result()

    def close(self) -> None:
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join()
        self.loop.close()


class RemoteEmbedder:
    def __init__(self, addresses: str, in_flight: int = 4, timeout_s: float = 120.0):
        self._loop = _LoopThread()
        self.in_flight = in_flight
        self.images_embedded = 0

        async def connect() -> EmbedderClient:  # a grpc.aio channel belongs to the loop it is created in
            return EmbedderClient(addresses, timeout_s=timeout_s)

        try:
            self.client = self._loop.run(connect())
            info = self._loop.run(self.client.info())
        except BaseException:
            self._loop.close()
            raise
        self.model_id, self.descriptor_dim = info.model_id, info.descriptor_dim
        self.long_sides = tuple(info.long_sides) or (info.input_long_side,)  # the replicas' scales

    def _embed(
        self, images: Sequence[bytes | np.ndarray], names: Sequence[str], progress=None, local_features: bool = False
    ) -> Embedding:
        if not images:
            return Embedding(
                np.zeros((0, self.descriptor_dim), np.float32),
                self.model_id,
                [],
                QueryLocalFeatures([], "") if local_features else None,
            )
        result = self._loop.run(
            embed_in_chunks(
                self.client,
                images,
                names,
                expected_model_id=self.model_id,
                local_features=local_features,
                in_flight=self.in_flight,
                progress=progress,
            )
        )
        self.images_embedded += len(images)
        return result

    def embed_files(self, paths, progress=None) -> np.ndarray:
        paths = [str(p) for p in paths]
        try:
            images = [Path(p).read_bytes() for p in paths]
        except OSError as error:
            raise InputError(f"cannot read image: {error.strerror}", source=error.filename) from None
        return self._embed(images, paths, progress).descriptors

    def embed_with_local_features(self, images) -> tuple[np.ndarray, QueryLocalFeatures]:
        """Descriptors and the replicas' local features for re-ranking."""
        images = list(images)
        result = self._embed(images, [f"image {i}" for i in range(len(images))], local_features=True)
        return result.descriptors, result.local

    def embed_pixels(self, images, progress=None) -> np.ndarray:
        images = list(images)
        return self._embed(images, [f"image {i}" for i in range(len(images))], progress).descriptors

    def close(self) -> None:
        self._loop.run(self.client.close())
        self._loop.close()

    def __enter__(self) -> RemoteEmbedder:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class ClusterSearcher:
    """Same interface as vpr.search.LocalSearcher, answered by a router, `ROUTER_BATCH` queries per request.

    `retry_delays_s` (evaluations) asks again for a batch some city did not answer; `incomplete_queries`
    counts the queries still without every city's answer after that. `last_coverage`: the last batch's."""

    def __init__(
        self,
        router_address: str,
        embedder: RemoteEmbedder,
        timeout_s: float = 5.0,
        retry_delays_s: tuple[float, ...] = (),
        calibrations=None,
    ):
        self.router_address, self.embedder, self.timeout_s = router_address, embedder, timeout_s
        self.calibrations = calibrations  # {model id: vpr.calibration.Calibration}; None: the packaged ones
        self.retry_delays_s = retry_delays_s
        self.last_coverage: router_pb2.Coverage | None = None
        self.incomplete_queries = 0

    def search_sequence(
        self,
        descriptors: np.ndarray,
        options: SearchOptions,
        sequence,
        thumbs=None,
        local: QueryLocalFeatures | None = None,
    ) -> list[list[Prediction]]:
        """The frames as one router request (a sequence is not cut into ROUTER_BATCH slices: each frame's
        answer depends on the frames before it); each shard searches its city's order, with the frames'
        thumbnails (vpr.pixels) where they were sent, and verifies each frame's candidates when re-ranked."""
        request = search_request(descriptors, self.embedder.model_id, options, local, sequence, thumbs)
        response, complete = until_complete(
            lambda: asyncio.run(self._search(request)), lambda answer: not answer.coverage.failed, self.retry_delays_s
        )
        self.last_coverage = response.coverage
        self.incomplete_queries += 0 if complete else len(descriptors)
        calibration = calibration_for(self.embedder.model_id, self.calibrations)  # for the no-match flag
        return [predictions_from_hits(list(r.hits), calibration=calibration) for r in response.results]

    def search_descriptors(
        self,
        descriptors: np.ndarray,
        options: SearchOptions,
        local: QueryLocalFeatures | None = None,
        views: list[int] | None = None,
    ) -> list[list[Prediction]]:
        """As LocalSearcher.search_descriptors; with ranking=voting the router votes each query's views, one
        request per run of queries with equal view counts (vpr.voting.equal_runs)."""
        check_views(options, views, len(descriptors))
        needs_local_features(options, local, len(descriptors))
        results = []
        calibration = calibration_for(self.embedder.model_id, self.calibrations)
        sizes = views or [1] * len(descriptors)
        offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(int)
        for first, count in equal_runs(sizes, ROUTER_BATCH):
            start, end = offsets[first], offsets[first + count]
            part = QueryLocalFeatures(local.features[start:end], local.settings_id) if local else None
            groups = count if views is not None else 0
            request = search_request(descriptors[start:end], self.embedder.model_id, options, part, vote_groups=groups)
            response, complete = until_complete(
                lambda: asyncio.run(self._search(request)),
                lambda answer: not answer.coverage.failed,
                self.retry_delays_s,
            )
            self.last_coverage = response.coverage
            self.incomplete_queries += 0 if complete else count
            results.extend(
                predictions_from_hits(list(r.hits), options.rerank_k > 0, calibration) for r in response.results
            )
        return results

    async def _search(self, request: router_pb2.RouterSearchRequest) -> router_pb2.RouterSearchResponse:
        async with RouterClient(self.router_address, timeout_s=deadline_s(self.timeout_s, request)) as router:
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
            raise TimeoutError(
                f"{city}: gallery local features still being extracted after {timeout_s:.0f}s "
                f"({ready} of {preparing[0].count} items)"
            )
        time.sleep(1.0)


def wait_for_version(router_address: str, city: str, version: str, timeout_s: float = 60.0) -> list[str]:
    """Block until every registered replica of `city` reports `version`; returns their addresses."""
    deadline = time.monotonic() + timeout_s
    while True:
        shards = _city_shards(router_address, city)
        if not shards:  # a new city: its shard may still be starting or registering
            if time.monotonic() > deadline:
                raise NotFoundError(
                    f"the router knows no shard of city {city!r} after {timeout_s:.0f}s: start one "
                    f"(python -m services.shard with VPR_SHARD_CITY={city})",
                    field="city",
                )
            time.sleep(0.5)
            continue
        if all(s.gallery_version == version for s in shards):
            return [s.address for s in shards]
        if time.monotonic() > deadline:
            behind = ", ".join(
                f"{s.address}={s.gallery_version or '?'}" for s in shards if s.gallery_version != version
            )
            raise TimeoutError(f"{city} replicas still not on {version} after {timeout_s:.0f}s: {behind}")
        time.sleep(0.5)
