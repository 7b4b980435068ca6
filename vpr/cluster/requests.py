"""What a search asks of the router: the one builder of RouterSearchRequest, and the deadline it is given.

    request = search_request(descriptors, model_id, SearchOptions(k=5, rerank_k=20), local)
    response = await router.search(request, timeout_s=deadline_s(5.0, request))

The gateway, the CLI, the Python API, the launcher and the tests build requests here; the router gives its
own and its shards' deadlines the same allowance, so a re-ranked request gets the same extra time in
every tier it crosses.
"""

from __future__ import annotations

import numpy as np

from vpr.cluster.channels import DEFAULT_MAX_MESSAGE_BYTES
from vpr.errors import InputError
from vpr.search import QueryLocalFeatures, SearchOptions, check_sequence_options, needs_local_features
from vpr.sequence import SequenceOptions, check_frames
from vpr.v1 import common_pb2, router_pb2
from vpr.wire import descriptors_to_proto, rerank_to_proto, sequence_to_proto

# A shard verifies its re-ranked queries one after another, and on one machine the shards of every city
# share its cores; so each deadline on a re-ranked request's path grows by this much per query
# (bench/bench_router.py and the gateway's batch tests show what a fixed deadline did to such batches).
RERANK_SECONDS_PER_QUERY = 0.5
# A sequence's frames are searched together, each against the city's whole order (the full matrix, with
# pixels every thumbnail), so its deadlines grow by about the most one frame costs at the full-matrix cap
# (bench/bench_sequence_scale.py --thumbs) per frame.
SEQUENCE_SECONDS_PER_FRAME = 0.1


def search_request(
    descriptors: np.ndarray,
    model_id: str,
    options: SearchOptions,
    local: QueryLocalFeatures | None = None,
    sequence: SequenceOptions | None = None,
    thumbs: np.ndarray | None = None,
    vote_groups: int = 0,
) -> router_pb2.RouterSearchRequest:
    """The router request for `descriptors` (of `model_id`) under `options`; re-ranked requests carry each
    query's local features (`local`, one set per query, checked here); with `sequence`, the descriptors
    are one sequence's frames in order (vpr.sequence; re-ranked, each shard verifies every frame), and
    `thumbs` their thumbnails (vpr.pixels) when the search may use raw pixels. With options.ranking ==
    "voting", the descriptors are the views of `vote_groups` images, equal in count (vpr.voting.equal_runs
    cuts a batch so), and the router votes each image's."""
    if (options.ranking == "voting") != (vote_groups > 0):
        raise InputError("ranking=voting sends views: give vote_groups, and only then", field="vote_groups")
    request = router_pb2.RouterSearchRequest(
        queries=descriptors_to_proto(descriptors, model_id),
        k=options.k,
        cities=list(options.cities),
        precision=options.precision,
        vote_groups=vote_groups,
    )
    if sequence is not None:
        check_sequence_options(options)
        check_frames(len(descriptors))
        request.sequence.CopyFrom(sequence_to_proto(sequence, thumbs))
    if needs_local_features(options, local, len(descriptors)):
        request.rerank.CopyFrom(rerank_to_proto(local, options.rerank_k))
    if options.geo_filter:
        (lat, lng), radius_m = options.geo_filter
        request.circle.CopyFrom(common_pb2.GeoCircle(lat=lat, lng=lng, radius_m=radius_m))
    check_request_size(request)
    return request


def check_request_size(request: router_pb2.RouterSearchRequest, limit: int = DEFAULT_MAX_MESSAGE_BYTES) -> None:
    """InputError (field files) for a request no tier would accept: over the cluster's gRPC message limit
    (a long re-ranked sequence: each frame's local features travel with it), said before it is sent."""
    size = request.ByteSize()
    if size > limit:
        features = " and local features" if request.HasField("rerank") else ""
        raise InputError(
            f"the descriptors{features} of these {request.queries.count} images come to {size / 2**20:.1f} MiB, "
            f"over the cluster's {limit / 2**20:.0f} MiB message limit; send fewer files"
            + (" or rerank=off" if features else ""),
            field="files",
        )


def deadline_s(base_s: float, request: router_pb2.RouterSearchRequest) -> float:
    """`base_s` plus the allowances of `request`: per re-ranked query, and per frame of a sequence."""
    count = request.queries.count
    rerank = RERANK_SECONDS_PER_QUERY * count if request.HasField("rerank") else 0.0
    return base_s + rerank + (SEQUENCE_SECONDS_PER_FRAME * count if request.HasField("sequence") else 0.0)
