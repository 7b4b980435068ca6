"""The Embedder rpcs: map requests onto the batcher and domain errors onto gRPC status codes.

Nothing here decodes on the event loop: `prepare_input` runs in the batcher's decode threads and goes
through vpr.images.decode_image (the product's one decoder, with its pixel and format limits) and
vpr.images.resize_long_side (the product's one resize policy).
"""

from __future__ import annotations

import asyncio
import logging
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from functools import partial

import grpc
import numpy as np
import torch

from services.embedder.backends import InferenceBackend
from services.embedder.batcher import MicroBatcher, QueueFullError
from services.embedder.cache import CACHE_HITS, CACHE_MISSES, image_key, pack, unpack
from services.runtime import abort
from vpr.cluster.cache import Cache, NoCache
from vpr.cluster.channels import RETRY_AFTER_KEY
from vpr.embedding import Embedder
from vpr.errors import InputError
from vpr.images import decode_image, resize_long_side
from vpr.multiscale import combine_scales
from vpr.rerank import LocalFeatureExtractor, settings_for
from vpr.search import QueryLocalFeatures
from vpr.v1 import embedder_pb2, embedder_pb2_grpc
from vpr.wire import descriptors_to_proto, local_features_to_proto

log = logging.getLogger(__name__)

MAX_NAMED_ERRORS = 5


@dataclass(frozen=True)
class PreparedImage:
    scales: tuple[np.ndarray, ...]  # resized to each of the replica's long sides
    exif_gps: tuple[float, float] | None
    original: np.ndarray | None = None  # as decoded, kept only when local features are asked for


def image_label(image: embedder_pb2.ImageInput, index: int) -> str:
    return f"images[{index}] ({image.name!r})" if image.name else f"images[{index}]"


def prepare_input(
    image: embedder_pb2.ImageInput,
    index: int,
    *,
    max_pixels: int,
    long_sides: tuple[int, ...],
    keep_original: bool = False,
) -> PreparedImage:
    """Decode (or unpack) one ImageInput and resize it to each long side (the product's one resize
    policy, vpr.images.resize_long_side); InputError names the image."""
    label = image_label(image, index)
    source = image.WhichOneof("source")
    if source == "encoded":
        decoded = decode_image(image.encoded, source=label, max_pixels=max_pixels)
        return PreparedImage(
            tuple(resize_long_side(decoded.pixels, side) for side in long_sides),
            decoded.exif_gps,
            decoded.pixels if keep_original else None,
        )
    if source == "pixels":
        tensor = image.pixels
        height, width = tensor.height, tensor.width
        if height == 0 or width == 0:
            raise InputError(f"pixels: height and width must be positive, got {height}×{width}", source=label)
        if height * width > max_pixels:
            raise InputError(
                f"pixels: {width}×{height} = {width * height} pixels exceeds the limit of {max_pixels}", source=label
            )
        expected = height * width * 3
        if len(tensor.data) != expected:
            raise InputError(
                f"pixels: {len(tensor.data)} bytes for {height}×{width}×3 uint8 (needs {expected})", source=label
            )
        pixels = np.frombuffer(tensor.data, dtype=np.uint8).reshape(height, width, 3)
        return PreparedImage(
            tuple(np.ascontiguousarray(resize_long_side(pixels, side)) for side in long_sides),
            None,
            pixels if keep_original else None,
        )
    raise InputError("image has neither 'encoded' bytes nor 'pixels'", source=label)


class EmbedderServicer(embedder_pb2_grpc.EmbedderServicer):
    """Serves once `attach` has given it a probed backend; until then every rpc is UNAVAILABLE."""

    def __init__(self, *, max_images_per_request: int, max_pixels: int, cache: Cache | None = None):
        self.max_images_per_request = max_images_per_request
        self.max_pixels = max_pixels
        self.cache = cache or NoCache()  # recent descriptors by image (services.embedder.cache)
        self.backend: InferenceBackend | None = None
        self.batcher: MicroBatcher | None = None
        self.embedder = None  # vpr.embedding.Embedder: the model, its long sides, the backend as its engine
        self.model_id = ""  # the descriptors' id: the model's, plus "-ms320+512" when multi-scale
        self.extractor = None  # vpr.rerank.LocalFeatureExtractor on that embedder
        # Re-ranked queries (local features asked for) run in this thread, one at a time, on the same thread
        # budget: their descriptor and local features come out of the same forward passes.
        self._local_pool = ThreadPoolExecutor(1, thread_name_prefix="local-features")
        self.threads = 1
        self.requests_served = 0  # successful Embed rpcs; tests and operators see the balancing
        self.images_served = 0
        self.images_cached = 0  # of those, answered from the cache

    def attach(
        self,
        backend: InferenceBackend,
        batcher: MicroBatcher,
        embedder: Embedder,
        threads: int = 1,
        local_features: str = "full",
    ) -> None:
        """`embedder`: the replica's descriptor, its passes run on `backend`; `local_features`: the format
        of the query local features it extracts (vpr.rerank.settings_for), the shards' too."""
        self.backend, self.batcher, self.embedder, self.threads = backend, batcher, embedder, threads
        self.model_id = embedder.model_id
        self.extractor = LocalFeatureExtractor(embedder, settings_for(embedder.long_sides, local_features))

    def _with_local_features(self, images: list[np.ndarray]) -> tuple[np.ndarray, QueryLocalFeatures]:
        if torch.get_num_threads() != self.threads:  # per calling thread under OpenMP
            torch.set_num_threads(self.threads)
        descriptors, local = self.extractor.embed_with_local_features(images)
        return descriptors, QueryLocalFeatures(local, self.extractor.settings_id)

    async def _descriptors(self, prepared: list[PreparedImage]) -> np.ndarray:
        """Each scale through the micro-batcher; a multi-scale descriptor is the L2-normalised sum of the
        image's descriptors at its scales (vpr.multiscale.combine_scales, as vpr.embedding.Embedder computes it)."""
        rows = await self.batcher.embed([scale for item in prepared for scale in item.scales])
        return combine_scales(rows.reshape(len(prepared), len(self.embedder.long_sides), -1))

    async def _require_ready(self, context) -> None:
        if self.backend is None:
            await abort(context, grpc.StatusCode.UNAVAILABLE, "embedder is loading its model; not serving yet")

    async def Embed(self, request: embedder_pb2.EmbedRequest, context) -> embedder_pb2.EmbedResponse:
        await self._require_ready(context)
        model_id = self.model_id
        if request.expected_model_id and request.expected_model_id != model_id:
            await abort(
                context,
                grpc.StatusCode.FAILED_PRECONDITION,
                f"expected_model_id: request expects model {request.expected_model_id}, this replica serves {model_id}",
                field="expected_model_id",
            )
        count = len(request.images)
        if count == 0:
            await abort(
                context, grpc.StatusCode.INVALID_ARGUMENT, "images: at least one image is required", field="images"
            )
        if count > self.max_images_per_request:
            await abort(
                context,
                grpc.StatusCode.INVALID_ARGUMENT,
                f"images: {count} images exceed the limit of {self.max_images_per_request} "
                f"per request; split the request",
                field="images",
            )
        if request.local_features and self.extractor is None:
            await abort(
                context,
                grpc.StatusCode.FAILED_PRECONDITION,
                f"local_features: this replica ({self.backend.name}) cannot extract local features",
                field="local_features",
            )
        keys, hits = await self._cached(request)
        misses = [i for i, hit in enumerate(hits) if hit is None]
        embedded, local = None, None
        try:
            with self.batcher.admit(len(misses)):
                jobs = [
                    partial(
                        prepare_input,
                        request.images[index],
                        index,
                        max_pixels=self.max_pixels,
                        long_sides=() if request.local_features else self.embedder.long_sides,
                        keep_original=request.local_features,
                    )
                    for index in misses
                ]
                prepared = await self.batcher.decode(jobs)
                errors = [result for result in prepared if isinstance(result, BaseException)]
                if errors:
                    unexpected = [e for e in errors if not isinstance(e, InputError)]
                    if unexpected:
                        raise unexpected[0]
                    shown = "; ".join(str(e) for e in errors[:MAX_NAMED_ERRORS])
                    more = f" (and {len(errors) - MAX_NAMED_ERRORS} more)" if len(errors) > MAX_NAMED_ERRORS else ""
                    await abort(context, grpc.StatusCode.INVALID_ARGUMENT, shown + more, field="images")
                if request.local_features:  # resized per scale inside the passes, as the library does
                    embedded, local = await asyncio.get_running_loop().run_in_executor(
                        self._local_pool, self._with_local_features, [item.original for item in prepared]
                    )
                elif prepared:
                    embedded = await self._descriptors(prepared)
        except QueueFullError as error:
            await abort(
                context,
                grpc.StatusCode.RESOURCE_EXHAUSTED,
                str(error),
                trailing_metadata=((RETRY_AFTER_KEY, str(error.retry_after_ms)),),
            )
        for index, item in zip(misses, prepared):
            hits[index] = (None, item.exif_gps)
        descriptors = np.empty((count, self.backend.descriptor_dim), np.float32)
        for index, (row, _) in enumerate(hits):
            if row is not None:
                descriptors[index] = row
        if misses:
            descriptors[misses] = embedded
            await self.cache.set_many(
                {keys[i]: pack(descriptors[i], hits[i][1]) for i in misses if keys[i] is not None}
            )
        self.requests_served += 1
        self.images_served += count
        self.images_cached += count - len(misses)
        exif = [
            embedder_pb2.ExifGps(present=True, lat=gps[0], lng=gps[1]) if gps else embedder_pb2.ExifGps(present=False)
            for _, gps in hits
        ]
        response = embedder_pb2.EmbedResponse(descriptors=descriptors_to_proto(descriptors, model_id), exif_gps=exif)
        if local is not None:
            response.local_features.CopyFrom(local_features_to_proto(local))
        return response

    async def _cached(self, request: embedder_pb2.EmbedRequest) -> tuple[list[str | None], list[tuple | None]]:
        """Each image's cache key and, where the cache holds it, its (descriptor, EXIF position); nothing
        is looked up for local features, which are not cached."""
        count = len(request.images)
        if request.local_features or not self.cache.enabled:
            return [None] * count, [None] * count
        # hashing megabytes of uploads off the event loop
        keys = await asyncio.to_thread(lambda: [image_key(self.model_id, image) for image in request.images])
        values = iter(await self.cache.get_many([key for key in keys if key is not None]))
        dim = self.backend.descriptor_dim
        hits = [None if key is None else unpack(next(values) or b"", dim) for key in keys]
        found = sum(hit is not None for hit in hits)
        CACHE_HITS.inc(found)
        CACHE_MISSES.inc(sum(key is not None for key in keys) - found)
        return keys, hits

    def close(self) -> None:
        self._local_pool.shutdown(wait=False, cancel_futures=True)

    async def Info(self, request: embedder_pb2.EmbedderInfoRequest, context) -> embedder_pb2.EmbedderInfo:
        await self._require_ready(context)
        return embedder_pb2.EmbedderInfo(
            model_id=self.model_id,
            descriptor_dim=self.backend.descriptor_dim,
            input_long_side=self.embedder.model.input_long_side,
            backend=self.backend.name,
            max_batch=self.batcher.max_batch,
            long_sides=self.embedder.long_sides,
        )
