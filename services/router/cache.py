"""The router's cache of recent answers (vpr.cluster.cache: Redis shared by the replicas, or an LRU).

The key hashes everything in the request that decides an answer. The gallery versions are not in
the key: a router's own view of them lags a publish by up to its Info refresh, and a router
replica that has not refreshed yet would find the old version's answer under the old key. The
cached answer names the versions it came from instead, and it is served only while the shards
confirm those versions (services.router.servicer), so once every replica serves a new version,
as `gallery update` waits for, no router answers from the old one.
A cache never fails a search: a Redis error counts in vpr_router_cache_errors_total and the
search goes on uncached.
"""

from __future__ import annotations

import hashlib
import struct

from prometheus_client import Counter

from vpr.cluster.cache import Cache
from vpr.cluster.cache import make_cache as make_shared_cache
from vpr.v1 import router_pb2

CACHE_HITS = Counter("vpr_router_cache_hits_total", "router answers served from the cache")
CACHE_MISSES = Counter("vpr_router_cache_misses_total", "router cache lookups that found nothing")
CACHE_ERRORS = Counter("vpr_router_cache_errors_total", "cache operations that failed (Redis down or slow)")


def cache_key(request: router_pb2.RouterSearchRequest) -> str:
    """sha256 of descriptors + model id + k + circle + cities + precision + voting + sequence (with its
    thumbnails) + re-ranking."""
    digest = hashlib.sha256()
    queries = request.queries
    digest.update(struct.pack("<II", queries.count, queries.dim))
    digest.update(queries.data)
    for text in (queries.model_id, ",".join(sorted(set(request.cities)))):
        digest.update(b"\x00" + text.encode())
    digest.update(struct.pack("<III", request.k, request.precision, request.vote_groups))
    if request.HasField("circle"):
        digest.update(struct.pack("<?ddd", True, request.circle.lat, request.circle.lng, request.circle.radius_m))
    if request.HasField("sequence"):
        sequence = request.sequence
        digest.update(b"\x00sequence" + struct.pack("<Iff", sequence.length, sequence.min_speed, sequence.max_speed))
        # Raw pixels change the answer: their mode, weight and the frames' thumbnails (vpr.pixels).
        digest.update(b"\x00pixels" + sequence.pixels.encode() + struct.pack("<f", sequence.pixel_weight))
        digest.update(hashlib.sha256(sequence.thumbnails).digest())
    if request.HasField("rerank"):
        digest.update(b"\x00rerank" + struct.pack("<I", request.rerank.k) + request.rerank.queries.settings_id.encode())
        for features in request.rerank.queries.features:
            digest.update(struct.pack("<I", len(features)) + features)
    return digest.hexdigest()


def make_cache(settings) -> Cache:
    return make_shared_cache(settings, name="router cache", errors=CACHE_ERRORS)
