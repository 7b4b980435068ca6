"""Asyncio micro-batcher: images of concurrent requests share forward passes, one shape per batch.

    with batcher.admit(len(jobs)):               # QueueFullError when max_queue images are in flight
        prepared = await batcher.decode(jobs)    # decode + resize in the decode threads
        descriptors = await batcher.embed(arrays)

Admission counts every image from before its decode until its descriptor is back, so memory is
bounded by max_queue prepared images (plus decode_workers full-size decodes), never by the load.
A single worker coroutine forms batches: it takes the shape whose oldest image has waited longest,
waits at most max_wait_ms for that shape to fill up to max_batch, and runs the batch in a one-thread
executor (the backend's own intra-op threads do the parallel work), so the event loop keeps serving
health checks and admitting requests. Images that arrive during a forward pass form the next batch,
which is where most batching comes from under load.

Why the defaults (`bench/bench_embedder.py --service-sweep` measures them on the machine at hand; its output,
not this docstring, carries the figures): on a shared CPU a second intra-op thread makes every pass wait
for the slowest core, so a replica runs one thread and scales out by replicas, one per core; at one
thread batches of a few images cost nothing and pay once threads are raised on dedicated cores, so
max_batch=4; and waiting to fill a batch only adds latency, since under load the images that queue
during the forward pass in flight fill the next batch, so max_wait_ms=0.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np
from prometheus_client import Counter, Gauge, Histogram

log = logging.getLogger(__name__)

BATCH_SIZE = Histogram(
    "vpr_embedder_batch_size",
    "Images per forward pass",
    ["backend"],
    buckets=(1, 2, 3, 4, 6, 8, 12, 16, 24, 32, 64, 128, 256),
)
INFERENCE_SECONDS = Histogram(
    "vpr_embedder_inference_seconds",
    "Forward-pass time per batch",
    ["backend"],
    buckets=(0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5),
)
QUEUE_DEPTH = Gauge("vpr_embedder_queue_depth_images", "Images admitted and not yet answered", ["backend"])
IMAGES_EMBEDDED = Counter("vpr_embedder_images_embedded_total", "Images embedded (rate() gives images/s)", ["backend"])
IMAGES_REJECTED = Counter(
    "vpr_embedder_images_rejected_total", "Images refused because the queue was full", ["backend"]
)

RETRY_AFTER_MIN_MS, RETRY_AFTER_MAX_MS = 10, 10_000


class QueueFullError(Exception):
    """Admitting the request would exceed max_queue images; retry after `retry_after_ms`."""

    def __init__(self, requested: int, depth: int, capacity: int, retry_after_ms: int):
        self.requested, self.depth, self.capacity, self.retry_after_ms = requested, depth, capacity, retry_after_ms
        super().__init__(
            f"embedder queue full: {depth} of {capacity} images in flight, {requested} more "
            f"requested; retry after {retry_after_ms} ms"
        )


@dataclass
class _Pending:
    pixels: np.ndarray
    future: asyncio.Future
    enqueued_at: float = field(default=0.0)


def _log_crash(task: asyncio.Task) -> None:
    if not task.cancelled() and task.exception() is not None:  # restarted by the next embed()
        log.error("batch worker died", exc_info=task.exception())


class MicroBatcher:
    def __init__(
        self,
        run_batch: Callable[[np.ndarray], np.ndarray],
        *,
        backend: str,
        max_batch: int,
        max_wait_ms: float,
        max_queue: int,
        decode_workers: int,
        seconds_per_image: float = 0.02,
        clock: Callable[[], float] = time.monotonic,
    ):
        self._run_batch = run_batch
        self.backend = backend
        self.max_batch = max_batch
        self.max_wait_s = max_wait_ms / 1000.0
        self.max_queue = max_queue
        self._clock = clock
        self._seconds_per_image = seconds_per_image  # moving average; only used to size retry-after
        self._depth = 0
        self._pending: dict[tuple, deque[_Pending]] = {}
        self._arrived: asyncio.Event | None = None
        self._worker: asyncio.Task | None = None
        self._decode_pool = ThreadPoolExecutor(decode_workers, thread_name_prefix="embedder-decode")
        self._inference_pool = ThreadPoolExecutor(1, thread_name_prefix="embedder-inference")
        self.batches_run = 0
        self.images_embedded = 0
        QUEUE_DEPTH.labels(backend).set(0)

    # -- admission ----------------------------------------------------------------------------------
    @property
    def depth(self) -> int:
        return self._depth

    def retry_after_ms(self, requested: int) -> int:
        """Roughly when `requested` more images would fit: the excess drained at the measured rate."""
        excess = max(1, self._depth + requested - self.max_queue)
        estimate = math.ceil(excess * self._seconds_per_image * 1000.0)
        return int(min(max(estimate, RETRY_AFTER_MIN_MS), RETRY_AFTER_MAX_MS))

    @contextlib.contextmanager
    def admit(self, count: int) -> Iterator[None]:
        """Reserve `count` queue slots for the block, or raise QueueFullError at once."""
        if self._depth + count > self.max_queue:
            IMAGES_REJECTED.labels(self.backend).inc(count)
            raise QueueFullError(count, self._depth, self.max_queue, self.retry_after_ms(count))
        self._depth += count
        QUEUE_DEPTH.labels(self.backend).set(self._depth)
        try:
            yield
        finally:
            self._depth -= count
            QUEUE_DEPTH.labels(self.backend).set(self._depth)

    # -- work ---------------------------------------------------------------------------------------
    async def decode(self, jobs: Sequence[Callable[[], object]]) -> list[object]:
        """Run CPU-bound decode jobs in the decode threads; each result or the exception it raised."""
        loop = asyncio.get_running_loop()
        return await asyncio.gather(
            *(loop.run_in_executor(self._decode_pool, job) for job in jobs), return_exceptions=True
        )

    async def embed(self, images: Sequence[np.ndarray]) -> np.ndarray:
        """Descriptors (N, D) for prepared H×W×3 uint8 images, in order; batched with other requests."""
        self._ensure_worker()
        loop = asyncio.get_running_loop()
        now = self._clock()
        futures = []
        for pixels in images:
            future = loop.create_future()
            self._pending.setdefault(pixels.shape, deque()).append(_Pending(pixels, future, now))
            futures.append(future)
        self._arrived.set()
        rows = await asyncio.gather(*futures)  # cancelling the rpc cancels these: the worker skips them
        return np.stack(rows) if rows else np.zeros((0, 0), np.float32)

    def _ensure_worker(self) -> None:
        if self._worker is None or self._worker.done():
            self._arrived = asyncio.Event()
            self._worker = asyncio.get_running_loop().create_task(self._work(), name="embedder-batcher")
            self._worker.add_done_callback(_log_crash)

    def _oldest_shape(self) -> tuple | None:
        oldest, when = None, math.inf
        for shape, queue in list(self._pending.items()):
            while queue and queue[0].future.done():  # cancelled by its rpc
                queue.popleft()
            if not queue:
                del self._pending[shape]
            elif queue[0].enqueued_at < when:
                oldest, when = shape, queue[0].enqueued_at
        return oldest

    async def _work(self) -> None:
        while True:
            shape = self._oldest_shape()
            if shape is None:
                self._arrived.clear()
                await self._arrived.wait()
                continue
            queue = self._pending[shape]
            # Wait for this shape to fill, but never past its oldest image's deadline.
            while len(queue) < self.max_batch:
                remaining = queue[0].enqueued_at + self.max_wait_s - self._clock()
                if remaining <= 0:
                    break
                self._arrived.clear()
                try:
                    async with asyncio.timeout(remaining):
                        await self._arrived.wait()
                except TimeoutError:
                    break
            batch = []
            while queue and len(batch) < self.max_batch:
                item = queue.popleft()
                if not item.future.done():
                    batch.append(item)
            if not queue:
                self._pending.pop(shape, None)
            if batch:
                await self._run(batch)

    async def _run(self, batch: list[_Pending]) -> None:
        loop = asyncio.get_running_loop()
        pixels = np.stack([item.pixels for item in batch])
        started = time.perf_counter()
        try:
            descriptors = await loop.run_in_executor(self._inference_pool, self._run_batch, pixels)
        except Exception as error:  # a backend failure fails the rpcs in this batch, not the worker
            log.exception("inference failed on a batch of %d", len(batch))
            for item in batch:
                if not item.future.done():
                    item.future.set_exception(error)
            return
        elapsed = time.perf_counter() - started
        self._seconds_per_image = 0.8 * self._seconds_per_image + 0.2 * elapsed / len(batch)
        self.batches_run += 1
        self.images_embedded += len(batch)
        BATCH_SIZE.labels(self.backend).observe(len(batch))
        INFERENCE_SECONDS.labels(self.backend).observe(elapsed)
        IMAGES_EMBEDDED.labels(self.backend).inc(len(batch))
        for item, row in zip(batch, descriptors):
            if not item.future.done():
                item.future.set_result(row)

    def close(self) -> None:
        """Stop the worker and the threads (after the server has drained)."""
        if self._worker is not None:
            self._worker.cancel()
        self._decode_pool.shutdown(wait=False, cancel_futures=True)
        self._inference_pool.shutdown(wait=False, cancel_futures=True)
