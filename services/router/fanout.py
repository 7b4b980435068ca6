"""One city's part of a fan-out: round-robin replica, failover, hedging, all under a deadline."""

from __future__ import annotations

import asyncio
import logging
from dataclasses import dataclass, field

import grpc

from services.router.hedging import LatencyTracker
from services.router.registry import ShardEndpoint, ShardRegistry
from vpr.v1 import common_pb2, shard_pb2

log = logging.getLogger(__name__)

# A client error is the same on every replica: no failover, the router refuses the query.
NOT_RETRIED = (grpc.StatusCode.INVALID_ARGUMENT,)


@dataclass
class CityOutcome:
    city: str
    response: shard_pb2.ShardSearchResponse | None = None
    endpoint: ShardEndpoint | None = None  # the replica that answered
    failed_address: str = ""
    reason: str = ""
    hedged: int = 0
    failovers: int = 0
    refused: grpc.aio.AioRpcError | None = None  # INVALID_ARGUMENT from the shard: the router's answer too
    errors: list[str] = field(default_factory=list)


def _describe(error: grpc.aio.AioRpcError) -> str:
    details = (error.details() or "").splitlines()
    return f"{error.code().name}: {details[0]}" if details and details[0] else error.code().name


async def ask_city(
    city: str,
    replicas: list[ShardEndpoint],
    request: shard_pb2.ShardSearchRequest,
    *,
    deadline: float,
    shard_deadline_s: float,
    tracker: LatencyTracker,
    registry: ShardRegistry,
) -> CityOutcome:
    """The first good answer among `replicas` (in order) before `deadline` (event-loop time).

    The first replica is asked; on an error the next one is (failover); when the first is
    still silent after the city's hedge delay, the next one is asked as well (hedge).
    """
    loop = asyncio.get_running_loop()
    outcome = CityOutcome(city)
    waiting = list(replicas)
    running: dict[asyncio.Future, tuple[ShardEndpoint, float]] = {}
    hedge_after = tracker.hedge_delay(city)

    last_launch = loop.time()

    def launch() -> None:
        nonlocal last_launch
        last_launch = loop.time()
        endpoint = waiting.pop(0)
        timeout_s = max(0.001, min(shard_deadline_s, deadline - loop.time()))
        task = asyncio.ensure_future(endpoint.client.search(request, timeout_s=timeout_s))
        running[task] = (endpoint, loop.time())

    launch()
    last_address = replicas[0].address
    try:
        while running:
            now = loop.time()
            if now >= deadline:
                break
            hedge_at = last_launch + hedge_after if hedge_after is not None and not outcome.hedged and waiting else None
            timeout = deadline - now if hedge_at is None else max(0.0, min(deadline, hedge_at) - now)
            done, _ = await asyncio.wait(running, timeout=timeout, return_when=asyncio.FIRST_COMPLETED)
            if not done:
                if hedge_at is not None and loop.time() >= hedge_at - 1e-4:
                    outcome.hedged += 1
                    log.debug("hedging %s: %s silent after %.1f ms", city, replicas[0].name, hedge_after * 1e3)
                    launch()
                continue
            for task in done:
                endpoint, started = running.pop(task)
                last_address = endpoint.address
                try:
                    response = task.result()
                except grpc.aio.AioRpcError as error:
                    outcome.errors.append(f"{endpoint.address}: {_describe(error)}")
                    if error.code() in NOT_RETRIED:
                        outcome.refused = error
                        return outcome
                    if error.code() == grpc.StatusCode.UNAVAILABLE:
                        registry.mark_failed(endpoint, _describe(error))
                    outcome.reason = _describe(error)
                    if waiting and not running and loop.time() < deadline:
                        outcome.failovers += 1
                        launch()
                    continue
                tracker.record(city, loop.time() - started)
                endpoint.healthy = True
                outcome.response, outcome.endpoint = response, endpoint
                return outcome
        outcome.failed_address = last_address
        if running or not outcome.reason:
            outcome.reason = "DEADLINE_EXCEEDED: no replica answered within the request deadline"
        return outcome
    finally:
        for task in running:
            task.cancel()


# A shard verifies a re-ranked request's queries one after another, and every call must fit the
# per-shard deadline: a whole batch of re-ranked uploads in one call missed it. So re-ranked requests
# reach the shards in slices of this many queries, asked concurrently (each shard runs them on its
# search threads; the slices rotate over the city's replicas).
RERANK_QUERIES_PER_CALL = 4


def query_slices(request: shard_pb2.ShardSearchRequest) -> list[shard_pb2.ShardSearchRequest]:
    """The request itself, or, re-ranked with more than RERANK_QUERIES_PER_CALL queries, one request per
    slice of its queries (their descriptor rows and local features). A sequence is never cut: each frame's
    answer rests on the frames before it."""
    count = request.queries.count
    if not request.HasField("rerank") or request.HasField("sequence") or count <= RERANK_QUERIES_PER_CALL:
        return [request]
    row = request.queries.dim * 4
    slices = []
    for start in range(0, count, RERANK_QUERIES_PER_CALL):
        end = min(start + RERANK_QUERIES_PER_CALL, count)
        part = shard_pb2.ShardSearchRequest(
            queries=common_pb2.DescriptorBatch(
                data=request.queries.data[start * row : end * row],
                count=end - start,
                dim=request.queries.dim,
                model_id=request.queries.model_id,
            ),
            k=request.k,
            precision=request.precision,
            rerank=common_pb2.RerankRequest(
                k=request.rerank.k,
                queries=common_pb2.LocalFeatureBatch(
                    features=request.rerank.queries.features[start:end], settings_id=request.rerank.queries.settings_id
                ),
            ),
        )
        if request.HasField("circle"):
            part.circle.CopyFrom(request.circle)
        slices.append(part)
    return slices


async def ask_city_in_slices(
    city: str, replicas: list[ShardEndpoint], request: shard_pb2.ShardSearchRequest, **options
) -> CityOutcome:
    """ask_city for each of `query_slices(request)`, concurrently, as one CityOutcome: the slices' results
    in query order, or the first failed slice's failure (coverage is per city, so the city then counts as
    unanswered). Slices answered by different versions (a swap mid-request) report the first's version."""
    parts = query_slices(request)
    if len(parts) == 1:
        return await ask_city(city, replicas, request, **options)
    n = max(1, len(replicas))
    outcomes = await asyncio.gather(
        *(ask_city(city, replicas[i % n :] + replicas[: i % n], part, **options) for i, part in enumerate(parts))
    )
    merged = CityOutcome(
        city,
        hedged=sum(o.hedged for o in outcomes),
        failovers=sum(o.failovers for o in outcomes),
        errors=[error for o in outcomes for error in o.errors],
    )
    refused = next((o.refused for o in outcomes if o.refused is not None), None)
    failed = next((o for o in outcomes if o.response is None), None)
    if refused is not None:
        merged.refused = refused
    elif failed is not None:
        merged.failed_address, merged.reason = failed.failed_address, failed.reason
    else:
        first = outcomes[0].response
        merged.endpoint = outcomes[0].endpoint
        merged.response = shard_pb2.ShardSearchResponse(
            results=[hits for o in outcomes for hits in o.response.results],
            city=first.city,
            gallery_version=first.gallery_version,
            model_id=first.model_id,
        )
    return merged
