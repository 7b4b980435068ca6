"""The Router rpcs: select shards by geography and city, fan out, merge top-k exactly, report coverage."""

from __future__ import annotations

import asyncio
import logging

import grpc
from prometheus_client import Counter, Histogram

from services.router.cache import CACHE_HITS, CACHE_MISSES, cache_key
from services.router.config import RouterSettings
from services.router.fanout import ask_city_in_slices
from services.router.hedging import LatencyTracker
from services.router.partitions import CityPlan, Part, confirmed_version, plan_city
from services.router.registry import ShardRegistry
from services.router.selection import touches
from services.router.sequences import SequenceFrames
from services.router.voting import group_crops, vote
from services.runtime import abort, abort_for
from vpr.cluster.cache import Cache, get_one
from vpr.cluster.requests import deadline_s
from vpr.errors import InputError, ModelMismatchError, VPRError
from vpr.gallery.merge import merge_top_k
from vpr.search import SearchOptions, by_distance, check_sequence_options, verified_lists
from vpr.sequence import check_frames
from vpr.v1 import common_pb2, router_pb2, router_pb2_grpc, shard_pb2
from vpr.wire import descriptors_from_proto, sequence_from_proto

log = logging.getLogger(__name__)

FANOUT_WIDTH = Histogram(
    "vpr_router_fanout_width", "shards (cities) asked per search", buckets=(0, 1, 2, 3, 4, 6, 8, 12, 16, 32, 64)
)
PARTIAL_RESULTS = Counter("vpr_router_partial_results_total", "searches answered without every selected city")
HEDGES = Counter("vpr_router_hedges_total", "shard requests re-sent to a second replica", ["city"])
FAILOVERS = Counter("vpr_router_failovers_total", "shard requests retried on the next replica", ["city"])
SHARD_FAILURES = Counter("vpr_router_shard_failures_total", "cities missing from an answer", ["city"])

# Time kept back from the deadline for merging and answering.
ANSWER_MARGIN_S = 0.005


def _for_part(request: shard_pb2.ShardSearchRequest, part: Part) -> shard_pb2.ShardSearchRequest:
    """The shard request for one part: a split city's partitions are all asked for the same version."""
    if not part.version:
        return request
    asked = shard_pb2.ShardSearchRequest()
    asked.CopyFrom(request)
    asked.gallery_version = part.version
    return asked


class RouterServicer(router_pb2_grpc.RouterServicer):
    def __init__(self, settings: RouterSettings, registry: ShardRegistry, cache: Cache, tracker: LatencyTracker):
        self.settings = settings
        self.registry = registry
        self.cache = cache
        self.tracker = tracker
        self.sequences = SequenceFrames()  # online sequences' frames (SearchFrame)
        self._counted: set[str] = set()  # cities whose per-city counters exist (see _count_cities)

    def _check(self, request: router_pb2.RouterSearchRequest) -> SearchOptions:
        """Library validation of the request (field names and allowed values in the messages)."""
        descriptors_from_proto(request.queries)
        circle = request.circle if request.HasField("circle") else None
        rerank = request.rerank if request.HasField("rerank") else None
        options = SearchOptions(
            k=request.k,
            center=(circle.lat, circle.lng) if circle else None,
            radius_m=circle.radius_m if circle else None,
            precision=request.precision,
            rerank_k=max(1, rerank.k) if rerank else 0,
        )
        if rerank and len(rerank.queries.features) != request.queries.count:
            raise InputError(
                f"rerank.queries: {len(rerank.queries.features)} local feature sets for "
                f"{request.queries.count} queries",
                field="local_features",
            )
        if request.HasField("sequence"):
            # Checked here too, so a bad sequence is refused before any shard is asked.
            sequence_from_proto(request.sequence)
            check_sequence_options(options)
            check_frames(request.queries.count)
            if request.vote_groups:
                raise InputError("a sequence's frames are not crops of one image to vote over", field="vote_groups")
        if request.vote_groups and request.queries.count % request.vote_groups:
            raise InputError(
                f"{request.queries.count} queries cannot form {request.vote_groups} equal groups of crops",
                field="vote_groups",
            )
        known = self.registry.cities()
        unknown = [city for city in request.cities if city not in known]
        if unknown:
            raise InputError(f"unknown city {unknown[0]!r}; cities: {', '.join(known) or 'none'}", field="cities")
        models = self.registry.model_ids()
        if len(models) == 1:
            (cluster_model,) = models
            if request.queries.model_id != cluster_model:
                raise ModelMismatchError(
                    f"descriptors come from model {request.queries.model_id}, this cluster serves {cluster_model}",
                    field="model_id",
                )
        return options

    def _mixed_models(self) -> str | None:
        models = self.registry.model_ids()
        if len(models) <= 1:
            return None
        listed = "; ".join(f"{model} ({', '.join(sorted(names))})" for model, names in sorted(models.items()))
        return f"shards report different model ids, refusing to merge them: {listed}"

    def _select(self, request: router_pb2.RouterSearchRequest) -> list[str]:
        cities = sorted(set(request.cities)) or self.registry.cities()
        if not request.HasField("circle"):
            return cities
        selected = []
        for city in cities:
            boxes = [e.info.bbox for e in self.registry.endpoints_of(city) if e.info is not None]
            # A city no replica has described yet is asked anyway: coverage then says why it is missing.
            if not boxes or any(touches(request.circle, box) for box in boxes):
                selected.append(city)
        return selected

    async def Search(self, request: router_pb2.RouterSearchRequest, context) -> router_pb2.RouterSearchResponse:
        if not self.registry.cities():
            await abort(context, grpc.StatusCode.UNAVAILABLE, "no shards registered yet")
        try:
            self._check(request)
        except VPRError as error:
            await abort_for(context, error)
        mixed = self._mixed_models()
        if mixed:
            await abort(context, grpc.StatusCode.FAILED_PRECONDITION, mixed)
        selected = self._select(request)
        FANOUT_WIDTH.observe(len(selected))
        self._count_cities(selected)
        plans = [plan_city(city, self.registry.replicas(city)) for city in selected]
        split = [plan.city for plan in plans if plan.parts and plan.parts[0].partition is not None]
        if request.HasField("sequence") and split:
            error = InputError(
                f"{split[0]} is split into partitions, and a sequence is searched over a whole city's order",
                field="sequence",
            )
            await abort_for(context, error)
        parts = [part for plan in plans for part in plan.parts]

        if self.cache.enabled and not request.bypass_cache and selected and all(plan.parts for plan in plans):
            cached = await self._cached(request, plans)
            if cached is not None:
                return cached

        loop = asyncio.get_running_loop()
        budget_s = deadline_s(self.settings.request_deadline_s, request)
        remaining = context.time_remaining()
        if remaining is not None:
            budget_s = min(budget_s, remaining - ANSWER_MARGIN_S)
        deadline = loop.time() + max(0.0, budget_s)
        shard_request = shard_pb2.ShardSearchRequest(queries=request.queries, k=request.k, precision=request.precision)
        if request.HasField("circle"):
            shard_request.circle.CopyFrom(request.circle)
        if request.HasField("rerank"):
            shard_request.rerank.CopyFrom(request.rerank)
        if request.HasField("sequence"):
            shard_request.sequence.CopyFrom(request.sequence)
        outcomes = await asyncio.gather(
            *(
                ask_city_in_slices(
                    part.city,
                    part.replicas,
                    _for_part(shard_request, part),
                    deadline=deadline,
                    shard_deadline_s=deadline_s(self.settings.shard_deadline_s, request),
                    tracker=self.tracker,
                    registry=self.registry,
                )
                for part in parts
            )
        )

        refused = next((o.refused for o in outcomes if o.refused is not None), None)
        if refused is not None:
            # a shard's refusal goes on as it came, its details (the field) included
            await context.abort(refused.code(), refused.details(), tuple(refused.trailing_metadata() or ()))
        answered = [o for o in outcomes if o.response is not None]
        models = {o.response.model_id for o in answered} | {request.queries.model_id}
        if len(models) > 1:
            await abort(
                context,
                grpc.StatusCode.FAILED_PRECONDITION,
                f"shards answered with different model ids, refusing to merge them: {', '.join(sorted(models))}",
            )
        for part, outcome in zip(parts, outcomes):
            # a partition asked for its previous version answers with it: no news there
            if outcome.response is not None and not part.version:
                if outcome.endpoint.answered_other_version(outcome.response.gallery_version):
                    self.registry.refresh_soon(outcome.endpoint)

        if len(answered) == 1 and not request.vote_groups:
            results = answered[0].response.results  # one city's top-k is the merged top-k: no copying hit by hit
        else:
            # Re-ranked shard lists come best score first; a shard whose features were not ready answers
            # unverified, and that query's answer is then the global ranking (vpr.search.verified_lists).
            rerank = request.HasField("rerank")
            per_query = []
            for q in range(request.queries.count):
                lists = [list(o.response.results[q].hits) for o in answered]
                if request.HasField("sequence"):  # each city's frame list comes best sequence score first
                    per_query.append(merge_top_k(lists, request.k, distance=lambda hit: -hit.sequence_score))
                elif rerank and verified_lists(lists, lambda hit: hit.reranked):
                    per_query.append(merge_top_k(lists, request.k, distance=lambda hit: -hit.score))
                else:
                    merged = merge_top_k(by_distance(lists, rerank), request.k, distance=lambda hit: hit.distance)
                    per_query.append(merged)
            if request.vote_groups:
                per_query = [vote(group, request.k) for group in group_crops(per_query, request.vote_groups)]
            results = [common_pb2.HitList(hits=hits) for hits in per_query]

        failed = {o.city for o in outcomes if o.response is None} | {plan.city for plan in plans if plan.refusal}
        coverage = router_pb2.Coverage(
            asked=selected,
            answered=[city for city in selected if city not in failed],
            hedged=sum(o.hedged for o in outcomes),
        )
        for part, outcome in zip(parts, outcomes):
            if outcome.hedged:
                HEDGES.labels(outcome.city).inc(outcome.hedged)
            if outcome.failovers:
                FAILOVERS.labels(outcome.city).inc(outcome.failovers)
            if outcome.response is None:
                SHARD_FAILURES.labels(outcome.city).inc()
                reason = outcome.reason if part.partition is None else f"{part.name}: {outcome.reason}"
                coverage.failed.append(
                    router_pb2.ShardFailure(city=outcome.city, address=outcome.failed_address, reason=reason)
                )
        for plan in plans:
            if plan.refusal:
                SHARD_FAILURES.labels(plan.city).inc()
                coverage.failed.append(router_pb2.ShardFailure(city=plan.city, reason=plan.refusal))
        versions = {o.city: o.response.gallery_version for o in answered if o.city not in failed}
        response = router_pb2.RouterSearchResponse(
            results=results, coverage=coverage, gallery_versions=versions, model_id=request.queries.model_id
        )
        if coverage.failed:
            PARTIAL_RESULTS.inc()
            log.info("partial answer: %s", "; ".join(f"{f.city}@{f.address} {f.reason}" for f in coverage.failed))
        elif selected and self.cache.enabled:
            # Keyed by the versions that actually answered, so an entry's key always matches its content.
            await self.cache.set_many({cache_key(request): response.SerializeToString()})
        return response

    def _count_cities(self, cities: list[str]) -> None:
        """Start each city's hedge, failover and failure counters at 0 the first time it is asked: a counter
        first exported at 1 has no earlier sample, so Prometheus's rate() never sees that first event."""
        for city in set(cities) - self._counted:
            for counter in (HEDGES, FAILOVERS, SHARD_FAILURES):
                counter.labels(city)
            self._counted.add(city)

    async def _cached(self, request, plans: list[CityPlan]) -> router_pb2.RouterSearchResponse | None:
        """The cached answer, if the versions it came from are those the cities would be asked for now.

        The Info of one replica of each city (of each partition, for a split city) runs beside the cache
        read: a hit costs one Info round trip per part instead of a search, and never trusts this
        router's view of the versions, which lags.
        """
        stored, *infos = await asyncio.gather(
            get_one(self.cache, cache_key(request)),
            *(self.registry.confirm_info(part.replicas[0]) for plan in plans for part in plan.parts),
        )
        versions, at = {}, 0
        for plan in plans:
            versions[plan.city] = confirmed_version(infos[at : at + len(plan.parts)])
            at += len(plan.parts)
        if stored is not None:
            response = router_pb2.RouterSearchResponse.FromString(stored)
            if dict(response.gallery_versions) == versions:
                CACHE_HITS.inc()
                response.cached = True
                response.coverage.hedged = 0
                return response
        CACHE_MISSES.inc()
        return None

    async def SearchFrame(self, request: router_pb2.SequenceFrameRequest, context) -> router_pb2.SequenceFrameResponse:
        """One frame of an online sequence: a sequence search over the frames of it held here, up to this
        one (services/router/sequences.py); this frame's answer comes back."""
        try:
            rows = self.sequences.add(request)
        except VPRError as error:
            await abort_for(context, error)
        search = router_pb2.RouterSearchRequest()
        search.CopyFrom(request.search)
        search.queries.data = b"".join(rows)
        search.queries.count = len(rows)
        search.sequence.thumbnails = self.sequences.thumbnails(request, len(rows))
        search.bypass_cache = True  # the held frames change with every frame: an entry would not be asked again
        response = await self.Search(search, context)
        return router_pb2.SequenceFrameResponse(
            hits=response.results[-1],
            frame=request.frame,
            frames_used=len(rows),
            coverage=response.coverage,
            gallery_versions=dict(response.gallery_versions),
            model_id=response.model_id,
        )

    async def ListShards(self, request, context) -> router_pb2.ListShardsResponse:
        shards = []
        for endpoint in self.registry.endpoints():
            status = router_pb2.ShardStatus(city=endpoint.city, address=endpoint.address, healthy=endpoint.healthy)
            if endpoint.info is not None:
                status.gallery_version = endpoint.info.gallery_version
                status.model_id = endpoint.info.model_id
                status.bbox.CopyFrom(endpoint.info.bbox)
                status.count = endpoint.info.count
                status.local_features_preparing = endpoint.info.local_features_preparing
                status.local_features_ready = endpoint.info.local_features_ready
                status.partition = endpoint.info.partition
                status.partitions = endpoint.info.partitions or 1
            shards.append(status)
        return router_pb2.ListShardsResponse(shards=shards)
