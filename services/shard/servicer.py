"""The Shard rpcs over one city's published gallery version.

The servicer holds a reference to an immutable GalleryVersion. A reload opens the new version
completely (items, checksums, faiss index) and only then replaces the reference; a search in
flight keeps the object it started with, so nothing is ever mutated under a reader. Holding both
during the swap does not double the index memory: descriptors and items are memory-mapped from
segment files the versions share (vpr.gallery.store), so the new version costs only its new rows,
and an IVF-PQ index's search table, which cannot be mapped, moves from the old version to the new
once searches go to the new (vpr.gallery.store.move_search_table: each version then swaps its
index object, again by reference, and a search in flight keeps the one it began with).
"""

from __future__ import annotations

import asyncio
import functools
import logging
import threading
import time
from collections.abc import Awaitable, Callable
from concurrent.futures import ThreadPoolExecutor

import faiss
import torch
from prometheus_client import Gauge, Histogram, Info

from services.runtime import abort_for
from services.shard.config import ShardSettings
from vpr.errors import InputError, ModelMismatchError, NotFoundError, VPRError
from vpr.gallery.partitions import check_partition, partitions_of
from vpr.gallery.store import GalleryStore, GalleryVersion, move_search_table, partition_view
from vpr.multiscale import descriptor_model_id
from vpr.rerank import GalleryReranker, settings_for
from vpr.search import (
    SearchOptions,
    check_sequence_options,
    checked_reranker,
    needs_local_features,
    search_city,
    sequence_search_city,
)
from vpr.v1 import common_pb2, shard_pb2, shard_pb2_grpc
from vpr.wire import (
    bbox_to_proto,
    descriptors_from_proto,
    hit_to_proto,
    local_features_from_proto,
    sequence_from_proto,
    thumbs_from_proto,
)

log = logging.getLogger(__name__)

INDEX_ITEMS = Gauge("vpr_shard_index_items", "items in the served gallery version", ["city"])
INDEX_LOADED = Gauge("vpr_shard_index_loaded", "1 while the index is in memory", ["city"])
INDEX_MEMORY = Gauge("vpr_shard_index_memory_bytes", "bytes the loaded version maps for search", ["city"])
GALLERY = Info("vpr_shard_gallery", "the gallery version and model id served", ["city"])
SEARCH_LATENCY = Histogram(
    "vpr_shard_search_seconds",
    "faiss search + hit conversion per batch",
    ["city"],
    buckets=(0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5),
)


def _search_batch(
    gallery: GalleryVersion,
    queries,
    model_id: str,
    options: SearchOptions,
    reranker=None,
    local=None,
    extract_missing: bool = True,
) -> list:
    """The CPU part of a search (faiss, re-ranking, then metadata): runs in the search thread pool."""
    return [
        common_pb2.HitList(hits=[hit_to_proto(hit) for hit in row])
        for row in search_city(gallery, queries, model_id, options, reranker, local, extract_missing)
    ]


def _sequence_batch(
    gallery: GalleryVersion,
    queries,
    model_id: str,
    options: SearchOptions,
    sequence,
    thumbs=None,
    reranker=None,
    local=None,
    extract_missing: bool = True,
) -> list:
    """A sequence's frames over this city's order (vpr.sequence_gallery), with their thumbnails where the
    request carried them (vpr.pixels), each frame verified first when re-ranked: one HitList per frame."""
    return [
        common_pb2.HitList(hits=[hit_to_proto(hit) for hit in row])
        for row in sequence_search_city(
            gallery, queries, model_id, options, sequence, thumbs, reranker, local, extract_missing
        )
    ]


class ShardServicer(shard_pb2_grpc.ShardServicer):
    def __init__(
        self,
        settings: ShardSettings,
        *,
        clock: Callable[[], float] = time.monotonic,
        before_search: Callable[[shard_pb2.ShardSearchRequest], Awaitable[None]] | None = None,
    ):
        """`clock` drives idle unloading (tests inject one); `before_search` is a test hook (delays, faults)."""
        self.settings = settings
        self.city = settings.city
        self.store = GalleryStore(settings.store_root)
        self.clock = clock
        self.before_search = before_search
        self.gallery: GalleryVersion | None = None  # the loaded version; replaced whole, never mutated
        # A partition's shard also serves the version it swapped out, until routers have moved on (the
        # settings' partition says why); `newest_asked_at` is when a search first named `gallery`'s version.
        self.previous: GalleryVersion | None = None
        self.newest_asked_at: float | None = None
        self.swapped_at = 0.0
        self.manifest: dict | None = None  # the version served (or to be loaded on the first search)
        self.memory_bytes = 0
        self.last_used = clock()
        self.in_flight = 0
        self.seen_current: str | None = None  # last CURRENT pointer acted on by the watcher
        self._load_lock = asyncio.Lock()
        self._reranker = None  # vpr.rerank.GalleryReranker, made on the first re-ranked search (or preparation)
        self._local_ready: dict[str, int] = {}  # version -> items whose local features the preparation has seen cached
        self._local_failed: set[str] = set()  # versions whose preparation raised
        self._local_done: set[str] = set()  # versions whose preparation finished
        self._reranker_lock = threading.Lock()
        self._model = None  # the descriptor spec's VPRModel, loaded by the first check or re-ranked search
        self._model_lock = threading.Lock()
        self._prepare_pool = ThreadPoolExecutor(1, thread_name_prefix=f"local-features-{self.city}")
        # OpenMP's thread count is per calling thread: each search thread sets its own
        self._executor = ThreadPoolExecutor(
            settings.search_threads,
            thread_name_prefix=f"faiss-{self.city}",
            initializer=faiss.omp_set_num_threads,
            initargs=(settings.faiss_threads,),
        )

    # ---- lifecycle (driven by ShardServer) ----

    @property
    def ready(self) -> bool:
        """Serving-ready: index loaded, or (lazy) the published version's manifest validated."""
        return self.gallery is not None or (self.manifest is not None and not self.settings.eager_load)

    async def prepare(self) -> None:
        """At start and whenever not ready: find the published version; load it when eager."""
        current = self.store.current_version(self.city)
        if current is None:
            raise NotFoundError(f"no gallery published for city {self.city!r} under {self.store.root}", field="city")
        self.seen_current = current
        if self.settings.eager_load:
            await self._load(current)
        else:
            self._point_at(await asyncio.to_thread(self._manifest_of, current))

    def _manifest_of(self, version: str) -> dict:
        manifest = self.store.manifest(self.city, version)
        self.check_partition(manifest)
        self.check_model(manifest)
        return manifest

    def check_partition(self, manifest: dict) -> None:
        """InputError unless this shard's partition setting fits how the version is split."""
        partitions, partition = partitions_of(manifest), self.settings.partition
        if partitions > 1 and partition is None:
            raise InputError(
                f"{self.city} {manifest['version']} is split into {partitions} partitions: set VPR_SHARD_PARTITION "
                f"to the one this shard serves (0 to {partitions - 1})",
                field="partition",
            )
        if partition is not None:
            check_partition(partition, partitions, self.city)

    def spec_model(self):
        """The VPRModel of the shard's descriptor spec, loaded once (blocking)."""
        with self._model_lock:
            if self._model is None:
                self._model = self.settings.descriptor.load_model()
            return self._model

    def check_model(self, manifest: dict) -> None:
        """ModelMismatchError unless the descriptor spec produces the gallery's model id (blocking)."""
        if not self.settings.verify_model:
            return
        expected = descriptor_model_id(self.spec_model(), self.settings.long_sides)
        if expected != manifest["model_id"]:
            raise ModelMismatchError(
                f"this shard's descriptor spec produces {expected}, but {self.city} {manifest['version']} holds "
                f"{manifest['model_id']}: set VPR_MODEL / VPR_CHECKPOINT / VPR_INPUT_LONG_SIDE / VPR_LONG_SIDES "
                "as the embedders have them",
                field="model_id",
            )

    def _point_at(self, manifest: dict) -> None:
        self.manifest = manifest
        INDEX_ITEMS.labels(self.city).set(partition_view(manifest, self.settings.partition)["count"])
        GALLERY.labels(self.city).info({"version": manifest["version"], "model_id": manifest["model_id"]})

    async def _load(self, version: str | None) -> GalleryVersion:
        """Open `version` completely off the event loop, then swap the reference in one step."""
        async with self._load_lock:
            if self.gallery is not None and version is not None and self.gallery.version == version:
                return self.gallery
            started = time.perf_counter()
            manifest = await asyncio.to_thread(self.store.manifest, self.city, version)
            self.check_partition(manifest)
            # the version whose split was checked, even if CURRENT moves meanwhile; a swap opens it without
            # its search table and moves the table over below
            old = self.gallery
            opened = await asyncio.to_thread(
                functools.partial(self.store.open, search_table=old is None),
                self.city,
                manifest["version"],
                self.settings.partition,
            )
            await asyncio.to_thread(self.check_model, opened.manifest)
            memory = await asyncio.to_thread(lambda: opened.memory_bytes)
            previous = old.version if old else None
            if self.settings.partition is not None and old is not None:
                self.previous, self.newest_asked_at, self.swapped_at = old, None, self.clock()
            self.gallery, self.memory_bytes = opened, max(0, memory)
            self._point_at(opened.manifest)
            INDEX_LOADED.labels(self.city).set(1)
            INDEX_MEMORY.labels(self.city).set(self.memory_bytes)
            self.last_used = self.clock()
            log.info(
                "%s: serving %s (%d items, model %s; was %s) after %.2fs",
                self.city,
                opened.version,
                len(opened.items),
                opened.model_id,
                previous or "nothing",
                time.perf_counter() - started,
            )
            if old is not None:
                await asyncio.to_thread(move_search_table, old, opened)
            if self.settings.rerank_prepare:
                self._prepare_pool.submit(self._prepare_local_features, opened)
            return opened

    async def ensure_loaded(self) -> GalleryVersion:
        gallery = self.gallery
        if gallery is not None:
            return gallery
        if self.manifest is None:
            await self.prepare()
            if self.gallery is not None:
                return self.gallery
        return await self._load(self.manifest["version"])

    def check_idle(self) -> bool:
        """Drop the index after `idle_unload_s` without searches; True when it was dropped."""
        idle_s = self.settings.idle_unload_s
        if (
            idle_s <= 0
            or self.gallery is None
            or self.in_flight
            or self._load_lock.locked()
            or self.clock() - self.last_used < idle_s
        ):
            return False
        log.info("%s: unloading %s after %.0fs idle", self.city, self.gallery.version, self.clock() - self.last_used)
        self.gallery, self.memory_bytes = None, 0  # in-flight readers (none now) would keep their own reference
        self.previous = None
        INDEX_LOADED.labels(self.city).set(0)
        INDEX_MEMORY.labels(self.city).set(0)
        return True

    def check_previous(self) -> bool:
        """Drop the previous version `previous_grace_s` after a search first asked for the new one, or
        `previous_max_s` after the swap; True when it was dropped."""
        if self.previous is None:
            return False
        asked, now = self.newest_asked_at, self.clock()
        moved_on = asked is not None and now - asked >= self.settings.previous_grace_s
        if not moved_on and now - self.swapped_at < self.settings.previous_max_s:
            return False
        why = "routers ask for the new one" if moved_on else f"{self.settings.previous_max_s:.0f} s after the swap"
        log.info("%s: dropping %s (serving %s): %s", self.city, self.previous.version, self.gallery.version, why)
        self.previous = None
        return True

    async def version_asked(self, version: str) -> GalleryVersion:
        """The loaded version a search names: the served one, the previous one (a partition's shard keeps it
        while routers move on), or the store's published one, loaded now (this shard has not seen the
        pointer move yet). NotFoundError otherwise: the router asks another replica."""
        gallery = await self.ensure_loaded()
        if gallery.version != version:
            previous = self.previous
            if previous is not None and previous.version == version:
                return previous
            if version != await asyncio.to_thread(self.store.current_version, self.city):
                held = ", ".join(v.version for v in (gallery, previous) if v is not None)
                raise NotFoundError(f"this shard of {self.city} holds {held}, not {version}", field="gallery_version")
            self.seen_current = version
            gallery = await self._load(version)
        if self.newest_asked_at is None:
            self.newest_asked_at = self.clock()
        return gallery

    async def check_current(self) -> bool:
        """React to a moved CURRENT pointer: swap (loaded) or repoint (lazy). True when it moved."""
        current = self.store.current_version(self.city)
        if current is None or current == self.seen_current:
            return False
        self.seen_current = current
        try:
            if self.gallery is not None:
                await self._load(current)
            else:
                self._point_at(await asyncio.to_thread(self._manifest_of, current))
        except VPRError as error:
            log.error(
                "%s: cannot switch to %s, still serving %s: %s",
                self.city,
                current,
                self.manifest["version"] if self.manifest else "nothing",
                error,
            )
        return True

    def close(self) -> None:
        self._executor.shutdown(wait=False, cancel_futures=True)
        self._prepare_pool.shutdown(wait=False, cancel_futures=True)

    def wait_local_features(self, timeout_s: float | None = None) -> None:
        """Block until the preparations queued so far have finished (one FIFO thread runs them)."""
        self._prepare_pool.submit(lambda: None).result(timeout_s)

    def _prepare_local_features(self, gallery: GalleryVersion) -> None:
        """Background: cache the local features of every item of `gallery` that lacks them (one thread)."""
        torch.set_num_threads(1)  # searches keep the other cores
        try:
            started = time.perf_counter()
            self._local_ready[gallery.version] = 0

            def one_more(count: int) -> None:  # Info reports it: `vpr eval --rerank` waits for all of them
                self._local_ready[gallery.version] += count

            report = self.reranker(gallery).prepare(gallery, progress=one_more)
            self._local_done.add(gallery.version)
            log.info(
                "%s: local features of %s ready: %d extracted, %d cached (%.1f KB each) in %.1fs",
                self.city,
                gallery.version,
                report["extracted"],
                report["files"],
                report["bytes_per_image"] / 1024,
                time.perf_counter() - started,
            )
        except Exception:  # noqa: BLE001 - searches still extract what they need
            self._local_failed.add(gallery.version)  # Info stops saying "preparing": nobody waits for it
            log.exception("%s: preparing local features of %s failed", self.city, gallery.version)

    def preparing(self, version: str) -> bool:
        """True while the background preparation of `version`'s local features is still to finish. Searches
        then verify only candidates already cached and answer the others unverified at once: extracting them
        on the search path, beside the preparation, would take longer than any deadline."""
        return self.settings.rerank_prepare and version not in self._local_done and version not in self._local_failed

    def reranker(self, gallery: GalleryVersion):
        """Re-ranking happens here rather than in the router: verifying in the router would pull K gallery
        items' local features per query from every shard, while this way only the query's features (about
        as large as one item's) travel, once per shard, and the features stay beside the index that found
        the candidates (vpr.rerank.GalleryReranker says more). Loads the model on first use (in the search
        thread)."""
        with self._reranker_lock:  # a search and the preparation thread may both be first
            if self._reranker is None:
                # the gallery's scales and the cluster's format pick the frozen settings
                embedder = self.settings.descriptor.embedder(
                    model=self.spec_model(), cache_dir=self.store.root / ".onnx-cache"
                )
                settings = settings_for(embedder.long_sides, self.settings.local_features)
                self._reranker = GalleryReranker(self.store.root, embedder, settings)
                log.info("%s: re-ranking with %s", self.city, self._reranker.extractor.settings_id)
        served = self._reranker.extractor.embedder.model_id
        if served != gallery.model_id:
            raise ModelMismatchError(
                f"re-ranking model {served} is not the "
                f"gallery's {gallery.model_id}: set VPR_MODEL / VPR_CHECKPOINT / "
                "VPR_INPUT_LONG_SIDE / VPR_LONG_SIDES as the embedders have them",
                field="rerank",
            )
        return self._reranker

    # ---- rpcs ----

    async def Search(self, request: shard_pb2.ShardSearchRequest, context) -> shard_pb2.ShardSearchResponse:
        try:
            queries = descriptors_from_proto(request.queries)
            circle = request.circle if request.HasField("circle") else None
            rerank = request.rerank if request.HasField("rerank") else None
            options = SearchOptions(
                k=request.k,
                center=(circle.lat, circle.lng) if circle else None,
                radius_m=circle.radius_m if circle else None,
                precision=request.precision,
                rerank_k=max(1, rerank.k) if rerank else 0,
            )
            local = local_features_from_proto(rerank.queries) if rerank else None
            sequence = sequence_from_proto(request.sequence) if request.HasField("sequence") else None
            if sequence is not None:
                check_sequence_options(options)
            if self.before_search is not None:
                await self.before_search(request)
            self.in_flight += 1
            try:
                if request.gallery_version:
                    gallery = await self.version_asked(request.gallery_version)
                else:
                    gallery = await self.ensure_loaded()
                started = time.perf_counter()
                thumbs = thumbs_from_proto(request.sequence) if sequence is not None else None
                search = functools.partial(
                    self._search, gallery, queries, request.queries.model_id, options, local, sequence, thumbs
                )
                results = await asyncio.get_running_loop().run_in_executor(self._executor, search)
                SEARCH_LATENCY.labels(self.city).observe(time.perf_counter() - started)
            finally:
                self.in_flight -= 1
                self.last_used = self.clock()
        except VPRError as error:
            await abort_for(context, error)
        return shard_pb2.ShardSearchResponse(
            results=results, city=self.city, gallery_version=gallery.version, model_id=gallery.model_id
        )

    def _search(
        self, gallery: GalleryVersion, queries, model_id: str, options: SearchOptions, local, sequence=None, thumbs=None
    ) -> list:
        """A search (or, with `sequence`, a sequence search) of this city, in the search thread pool."""
        gallery.check_model(model_id)  # before the re-ranking model loads: the descriptors' error comes first
        preparing = self.preparing(gallery.version)
        if preparing and self._reranker is None:
            # the preparation loads the re-ranking model; waiting here for it would outlast the deadline
            needs_local_features(options, local, len(queries))
            reranker = None
        else:
            reranker = checked_reranker(options, local, len(queries), lambda: self.reranker(gallery))
        if sequence is not None:
            return _sequence_batch(
                gallery, queries, model_id, options, sequence, thumbs, reranker, local, not preparing
            )
        return _search_batch(gallery, queries, model_id, options, reranker, local, not preparing)

    async def Info(self, request, context) -> shard_pb2.ShardInfo:
        manifest = self.manifest
        if manifest is None:
            try:
                await self.prepare()
            except VPRError as error:
                await abort_for(context, error)
            manifest = self.manifest
        gallery, previous = self.gallery, self.previous
        view = partition_view(manifest, self.settings.partition)
        return shard_pb2.ShardInfo(
            city=self.city,
            gallery_version=manifest["version"],
            model_id=manifest["model_id"],
            count=view["count"],
            bbox=bbox_to_proto(view["bbox"]),
            memory_bytes=self.memory_bytes if gallery is not None else 0,
            loaded=gallery is not None,
            descriptor_dim=manifest["descriptor_dim"],
            index_type=manifest.get("index_type", "flat"),
            local_features_preparing=self.settings.rerank_prepare and manifest["version"] not in self._local_failed,
            local_features_ready=self._local_ready.get(manifest["version"], 0),
            partition=self.settings.partition or 0,
            partitions=partitions_of(manifest),
            held_versions=[v.version for v in (gallery, previous) if v is not None] or [manifest["version"]],
        )

    async def Reload(self, request: shard_pb2.ReloadRequest, context) -> shard_pb2.ShardInfo:
        """Loads even a lazy shard: an operator asking for a version wants it ready."""
        try:
            if request.version:
                self._manifest_of(request.version)  # NOT_FOUND naming the versions before any work
            else:
                self.seen_current = self.store.current_version(self.city)
            await self._load(request.version or None)
        except VPRError as error:
            await abort_for(context, error)
        return await self.Info(shard_pb2.ShardInfoRequest(), context)
