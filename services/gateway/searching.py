"""The search path behind both HTTP endpoints: validate, embed (embedders), route (router), shape, save, log.

    params = parse_search_params(values, settings)           # 4xx naming the field on bad input
    uploads = await read_uploads(files, settings)            # size limits + the library's decoder
    outcome = await engine.search(uploads, params)           # gRPC: embedder, then router
    saved, queries, folder, ms = await save_predictions(gateway, principal, outcome, params)
    entries = shape_results(outcome, saved, queries)         # then a history row (history.record_search)

Confidence and the no-match flag are the library's (vpr.search.confidences, vpr.calibration): for a model id
with a calibration (the packaged ones, plus settings.calibration_file), the calibrated probability that the
candidate is right, rounded to an integer 0–100, and per query `no_match` (the best distance lies beyond the
fitted no-match distance); for an uncalibrated model, the softmax over the returned candidates' distances
with T = 0.1 and `no_match` null. With re-ranking, the confidence is a softmax over the fused verification
scores; `no_match` still comes from the hits' global distances.
"""

from __future__ import annotations

import itertools
import logging
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING
from urllib.parse import quote

import grpc
from starlette.concurrency import run_in_threadpool

from services.gateway.auth import Principal
from services.gateway.config import GatewaySettings
from services.gateway.errors import ApiError, from_grpc_error
from services.gateway.forms import too_many_files
from services.gateway.metrics import TIER_LATENCY
from vpr.calibration import Calibration, calibration_for, calibrations_with
from vpr.cluster.clients import Embedding
from vpr.cluster.embedding import embed_in_chunks
from vpr.cluster.requests import deadline_s, search_request
from vpr.errors import InputError
from vpr.gallery.store import check_city
from vpr.geo import check_lat_lng
from vpr.images import decode_image
from vpr.pixels import PIXEL_MODES, upload_thumbnails
from vpr.poi import NearestPoi
from vpr.search import QueryLocalFeatures, SearchOptions, check_sequence_options
from vpr.sequence import (
    DEFAULT_LENGTH,
    DEFAULT_MAX_SPEED,
    DEFAULT_MIN_SPEED,
    DEFAULT_PIXEL_WEIGHT,
    DEFAULT_PIXELS,
    MAX_LENGTH,
    MAX_SPEED,
    SequenceOptions,
)
from vpr.v1 import common_pb2, router_pb2
from vpr.views import cut_queries
from vpr.voting import equal_runs
from vpr.wire import hit_confidences, hit_no_match

if TYPE_CHECKING:  # state.Gateway holds a SearchEngine: imported at run time it would be a cycle
    from services.gateway.state import Gateway

log = logging.getLogger(__name__)

MODEL_ID_TTL_S = 30.0
MAX_RADIUS_M = 20_037_509  # half the Earth's circumference: every point on Earth lies inside such a circle
TRUE, FALSE = ("1", "true", "on", "yes"), ("0", "false", "off", "no", "")
# Views per router request when voting: a panorama's 7 crops, twice, or 5 photos' 3 (vpr.voting.equal_runs);
# the router's re-rank allowance grows per query (vpr.cluster.requests.deadline_s), so batches stay small.
MAX_VIEWS_PER_REQUEST = 16


@dataclass(frozen=True)
class SearchParams:
    """A search request's parameters: the library's options, as the library validated them, and what only the
    gateway does with a search (how many predictions per query to save)."""

    options: SearchOptions
    save: int
    sequence: SequenceOptions | None = None  # the files are one sequence's frames, in order (vpr.sequence)
    # ranking=voting on the thesis endpoint with tot_q=N > 1: each N consecutive files are the views of one
    # place (voted as they are, not cut); 0: each file is one query, cut into views (vpr.views)
    files_per_query: int = 0

    @property
    def ranking(self) -> str:
        return self.options.ranking

    @property
    def k(self) -> int:
        return self.options.k

    @property
    def precision(self) -> int:
        return self.options.precision

    @property
    def center(self) -> tuple[float, float] | None:
        return self.options.center

    @property
    def radius_m(self) -> float | None:
        return self.options.radius_m

    @property
    def cities(self) -> tuple[str, ...]:
        return self.options.cities

    @property
    def rerank(self) -> bool:
        return self.options.rerank_k > 0

    @property
    def circle(self) -> tuple[float, float, float] | None:
        """The geo filter applies only when both coordinates and the radius are given."""
        if self.center is None or self.radius_m is None:
            return None
        return self.center[0], self.center[1], self.radius_m

    def to_record(self) -> dict:
        return {
            "k": self.k,
            "save": self.save,
            "precision": self.precision,
            "center": list(self.center) if self.center else None,
            "radius_m": self.radius_m,
            "cities": list(self.cities),
            "rerank": self.rerank,
            "ranking": self.ranking,
            "files_per_query": self.files_per_query or None,
            "sequence": None
            if self.sequence is None
            else {
                "length": self.sequence.length,
                "min_speed": self.sequence.min_speed,
                "max_speed": self.sequence.max_speed,
                "pixels": self.sequence.pixels,
                "pixel_weight": self.sequence.pixel_weight,
            },
        }


def _blank(value: str | None) -> bool:
    return value is None or value.strip() == ""


def _shown(number: int | float) -> str:
    return f"{number:g}" if isinstance(number, float) else str(number)


def _refused(name: str, number: int | float, allowed: str) -> ApiError:
    return ApiError(400, f"{_shown(number)} is not allowed; allowed: {allowed}", field=name)


def _integer(name: str, value: str | None, default: int, allowed: str) -> int:
    if _blank(value):
        return default
    try:
        return int(value.strip())
    except ValueError:
        raise ApiError(400, f"{value!r} is not an integer; allowed: {allowed}", field=name) from None


def _number(name: str, value: str | None) -> float | None:
    if _blank(value):
        return None
    try:
        return float(value.strip())
    except ValueError:
        raise ApiError(400, f"{value!r} is not a number", field=name) from None


def parse_search_params(values: Mapping[str, Sequence[str]], settings: GatewaySettings) -> SearchParams:
    """Parameters from merged query/form values (name -> values). Unknown names are ignored.

    The gateway turns the strings into numbers and applies only its own limits: max_k, the saved-prediction
    limit, the radius cap, rerank's words and city names. vpr.search.SearchOptions judges the rest (k and
    precision ranges, coordinates, a positive finite radius), so the rules live once, in the library; its
    refusal comes back as a 400 naming the HTTP field the client used and what that field allows.
    """

    def one(name: str) -> str | None:
        found = values.get(name)
        return found[-1] if found else None

    k_field = "num_preds_per_query" if not _blank(one("num_preds_per_query")) else "num_predictions"
    # The library's field -> (the HTTP field, what the client may send there): the words of a refusal.
    allowed = {
        "k": (k_field, f"1 to {settings.max_k}"),
        "precision": ("precision", "0 to 5"),
        "radius_m": ("radius", f"more than 0 to {MAX_RADIUS_M:g}"),
        "lat": ("center_lat", "-90 to 90"),
        "lng": ("center_lng", "-180 to 180"),
        "sequence_length": ("sequence_length", f"1 to {MAX_LENGTH}"),
        "min_speed": ("min_speed", f"more than 0 to {MAX_SPEED:g}, at most max_speed"),
        "max_speed": ("max_speed", f"more than 0 to {MAX_SPEED:g}"),
        "pixel_weight": ("pixel_weight", "more than 0 to 1"),
    }
    k = _integer(k_field, one(k_field), settings.default_k, allowed["k"][1])
    if k > settings.max_k:
        raise _refused(k_field, k, allowed["k"][1])
    save_allowed = f"0 to {settings.max_saved_predictions}"
    save = _integer("num_preds_to_save", one("num_preds_to_save"), 0, save_allowed)
    if not 0 <= save <= settings.max_saved_predictions:
        raise _refused("num_preds_to_save", save, save_allowed)
    save = min(k, save)  # more to save than predictions asked for saves them all
    precision = _integer("precision", one("precision"), 5, allowed["precision"][1])
    lat = _number("center_lat", one("center_lat"))
    lng = _number("center_lng", one("center_lng"))
    radius = _number("radius", one("radius"))
    if radius is not None and radius > MAX_RADIUS_M:
        raise _refused("radius", radius, allowed["radius_m"][1])
    cities: list[str] = []
    for entry in values.get("cities", []) + values.get("cities[]", []):
        for city in entry.split(","):
            if city.strip():
                try:
                    cities.append(check_city(city.strip()))
                except InputError as error:
                    raise ApiError(400, error.message, field="cities") from None
    rerank_value = (one("rerank") or "").strip().lower()
    if rerank_value not in TRUE + FALSE:
        raise ApiError(400, f"{rerank_value!r} is not allowed; allowed: on, off", field="rerank")
    ranking = one("ranking") or "distance"  # exactly as the schema's enum spells it; empty counts as absent
    sequence_value = (one("sequence") or "").strip().lower()
    if sequence_value not in TRUE + FALSE:
        raise ApiError(400, f"{sequence_value!r} is not allowed; allowed: true, false", field="sequence")
    pixels = (one("pixels") or DEFAULT_PIXELS).strip().lower()
    if pixels not in PIXEL_MODES:
        # At most 20 characters echoed: the value is the client's, of any length.
        raise ApiError(400, f"{pixels[:20]!r} is not allowed; allowed: {', '.join(PIXEL_MODES)}", field="pixels")
    length = _integer("sequence_length", one("sequence_length"), DEFAULT_LENGTH, allowed["sequence_length"][1])
    min_speed = _number("min_speed", one("min_speed"))
    pixel_weight = _number("pixel_weight", one("pixel_weight"))
    pixel_weight = DEFAULT_PIXEL_WEIGHT if pixel_weight is None else pixel_weight
    max_speed = _number("max_speed", one("max_speed"))
    min_speed = DEFAULT_MIN_SPEED if min_speed is None else min_speed
    max_speed = DEFAULT_MAX_SPEED if max_speed is None else max_speed
    center = (lat, lng) if lat is not None and lng is not None else None
    sent = {
        "k": k,
        "precision": precision,
        "radius_m": radius,
        "lat": lat,
        "lng": lng,
        "sequence_length": length,
        "min_speed": min_speed,
        "pixel_weight": pixel_weight,
        "max_speed": max_speed,
    }
    try:
        if center is None and (lat is not None or lng is not None):
            # A lone coordinate filters nothing, yet one out of range is refused as it would be in a pair.
            check_lat_lng(0.0 if lat is None else lat, 0.0 if lng is None else lng)
        options = SearchOptions(
            k=k,
            center=center,
            radius_m=radius,
            cities=tuple(dict.fromkeys(cities)),
            precision=precision,
            rerank_k=settings.rerank_candidates if rerank_value in TRUE else 0,
            ranking=ranking,
        )
        sequence = None
        if sequence_value in TRUE:
            sequence = SequenceOptions(
                length=length,
                min_speed=min_speed,
                max_speed=max_speed,
                pixels=pixels,
                pixel_weight=pixel_weight,
            )
            check_sequence_options(options)
    except InputError as error:
        if error.field not in allowed:
            raise ApiError(400, error.message, field=error.field) from None
        name, words = allowed[error.field]
        raise _refused(name, sent[error.field], words) from None
    return SearchParams(options=options, save=save, sequence=sequence)


def with_tot_q(params: SearchParams, value: str | None, files: int) -> SearchParams:
    """The thesis endpoint's `tot_q`: with ranking=voting, N > 1 says each N consecutive files are the views of
    one place (so `files` must be a multiple of N). Otherwise it stays what the thesis's clients send it as,
    informational (they send tot_q=7 with one file), and is ignored."""
    if params.ranking != "voting":
        return params
    allowed = f"a divisor of the {files} files uploaded (each N files are the views of one place)"
    tot_q = _integer("tot_q", value, 0, allowed)
    if tot_q <= 1:
        return params
    if files % tot_q:
        raise _refused("tot_q", tot_q, allowed)
    return replace(params, files_per_query=tot_q)


@dataclass(frozen=True)
class Upload:
    name: str
    data: bytes
    field: str  # "files[2]": where the client put it, for error messages


async def read_uploads(files: list[tuple[str, object]], settings, sequence: bool = False) -> list[Upload]:
    """(form field, UploadFile) pairs -> checked uploads: at most max_files_per_request, or a `sequence`'s
    max_sequence_files. Sizes first, then the library's decoder (pixel limit, allowed formats), so a bad
    file is refused before it costs the cluster anything."""
    if not files:
        raise ApiError(
            400,
            f"no image uploaded; send 1 to {settings.max_files_per_request} files as multipart form fields",
            field="files",
        )
    limit = settings.max_sequence_files if sequence else settings.max_files_per_request
    if len(files) > limit:  # several file fields together (the form counts each)
        raise too_many_files(settings)
    uploads = []
    for index, (name, upload) in enumerate(files):
        label = f"{name}[{index}]" if not name.endswith("]") else f"{name[:-2]}[{index}]"
        data = await upload.read(settings.max_file_bytes + 1)
        if len(data) > settings.max_file_bytes:
            raise ApiError(
                413, f"{upload.filename or label} is larger than {settings.max_file_bytes} bytes", field=label
            )
        uploads.append(Upload(upload.filename or f"query{index}.jpg", data, label))

    def check(upload: Upload) -> None:
        try:
            decode_image(upload.data, source=upload.name, max_pixels=settings.max_pixels)
        except InputError as error:
            raise ApiError(400, f"{upload.name}: {error.message}", field=upload.field) from None

    for upload in uploads:
        await run_in_threadpool(check, upload)
    return uploads


@dataclass
class SearchOutcome:
    queries: list[Upload]
    model_id: str
    exif_gps: list[tuple[float, float] | None]
    results: list[list[common_pb2.Hit]]
    coverage: dict
    gallery_versions: dict[str, str]
    latency_ms: dict[str, float] = field(default_factory=dict)
    rerank: bool = False  # re-ranking was asked for: predictions say whether they were verified
    calibration: Calibration | None = None  # the descriptor model's confidence calibration, when it has one
    views: list[int] | None = None  # ranking=voting: each query's number of views that voted


def coverage_dict(coverage: router_pb2.Coverage) -> dict:
    return {
        "asked": list(coverage.asked),
        "answered": list(coverage.answered),
        "failed": [{"city": f.city, "address": f.address, "reason": f.reason} for f in coverage.failed],
        "hedged": coverage.hedged,
    }


class SearchEngine:
    """Embedder and router clients (grpc.aio, created in the serving loop) and what the gateway knows of them."""

    def __init__(self, embedder, router, settings):
        self.embedder, self.router, self.settings = embedder, router, settings
        self.calibrations = calibrations_with(settings.calibration_file)  # read once: a bad file fails the start
        self._model_id: tuple[float, str | None] = (-math.inf, None)

    async def cluster_model_id(self) -> str | None:
        """The model the shards serve (from ListShards, cached): the embedders must match it or refuse."""
        fetched_at, model_id = self._model_id
        if time.monotonic() - fetched_at < MODEL_ID_TTL_S and model_id:
            return model_id
        try:
            shards = (await self.router.list_shards(timeout_s=self.settings.ready_timeout_s)).shards
        except grpc.aio.AioRpcError:
            return model_id
        models = {s.model_id for s in shards if s.model_id}
        model_id = models.pop() if len(models) == 1 else None  # several: the router refuses, and says why
        self._model_id = (time.monotonic(), model_id)
        return model_id

    async def embed(
        self, uploads: list[Upload], expected_model_id: str | None = None, local_features: bool = False
    ) -> Embedding:
        """Descriptors, model id, EXIF positions and (when asked) local features, chunked over the replicas."""
        try:
            return await embed_in_chunks(
                self.embedder,
                [u.data for u in uploads],
                [u.name for u in uploads],
                expected_model_id=expected_model_id,
                local_features=local_features,
                timeout_s=self.settings.embedder_timeout_s,
            )
        except grpc.aio.AioRpcError as error:
            raise from_grpc_error(error, "embedder") from None

    async def search(self, uploads: list[Upload], params: SearchParams) -> SearchOutcome:
        if params.ranking == "voting":
            return await self.search_views(uploads, params)
        latency: dict[str, float] = {}
        started = time.perf_counter()
        embedding = await self.embed(uploads, await self.cluster_model_id(), local_features=params.rerank)
        latency["embed_ms"] = (time.perf_counter() - started) * 1000
        TIER_LATENCY.labels("embedder").observe(latency["embed_ms"] / 1000)
        # Tiny frames also travel as thumbnails (vpr.pixels), for the shards' raw-pixel differences.
        thumbs = (
            None if params.sequence is None else upload_thumbnails([u.data for u in uploads], params.sequence.pixels)
        )
        request = search_request(
            embedding.descriptors, embedding.model_id, params.options, embedding.local, params.sequence, thumbs
        )
        routed = time.perf_counter()
        response = await self._route(request)
        latency["route_ms"] = (time.perf_counter() - routed) * 1000
        TIER_LATENCY.labels("router").observe(latency["route_ms"] / 1000)
        return SearchOutcome(
            queries=uploads,
            model_id=embedding.model_id,
            exif_gps=embedding.exif_gps,
            results=[list(hits.hits) for hits in response.results],
            coverage=coverage_dict(response.coverage),
            gallery_versions=dict(response.gallery_versions),
            latency_ms=latency,
            rerank=params.rerank,
            calibration=calibration_for(embedding.model_id, self.calibrations),
        )

    async def _route(self, request):
        """One router search under the request's deadline; a router error becomes the gateway's."""
        try:
            return await self.router.search(request, timeout_s=deadline_s(self.settings.router_timeout_s, request))
        except grpc.aio.AioRpcError as error:
            raise from_grpc_error(error, "router") from None

    async def search_views(self, uploads: list[Upload], params: SearchParams) -> SearchOutcome:
        """ranking=voting: each query's views (vpr.views cuts each file; or, with files_per_query, the files
        themselves) are embedded, and the router votes them (vote_groups), one request per run of queries
        with equal view counts (vpr.voting.equal_runs). A query's first file stands for it in the answer."""
        latency: dict[str, float] = {}
        started = time.perf_counter()
        pixels, views, queries, gps = await run_in_threadpool(self._views, uploads, params.files_per_query)
        latency["views_ms"] = (time.perf_counter() - started) * 1000
        started = time.perf_counter()
        names = [f"{query.name} view {i}" for query, size in zip(queries, views) for i in range(size)]
        try:
            embedding = await embed_in_chunks(
                self.embedder,
                pixels,
                names,
                expected_model_id=await self.cluster_model_id(),
                local_features=params.rerank,
                timeout_s=self.settings.embedder_timeout_s,
            )
        except grpc.aio.AioRpcError as error:
            raise from_grpc_error(error, "embedder") from None
        latency["embed_ms"] = (time.perf_counter() - started) * 1000
        TIER_LATENCY.labels("embedder").observe(latency["embed_ms"] / 1000)
        routed = time.perf_counter()
        offsets = [0, *itertools.accumulate(views)]
        responses = []
        for first, count in equal_runs(views, MAX_VIEWS_PER_REQUEST):
            start, end = offsets[first], offsets[first + count]
            local = embedding.local
            part = QueryLocalFeatures(local.features[start:end], local.settings_id) if local else None
            request = search_request(
                embedding.descriptors[start:end], embedding.model_id, params.options, part, vote_groups=count
            )
            responses.append(await self._route(request))
        latency["route_ms"] = (time.perf_counter() - routed) * 1000
        TIER_LATENCY.labels("router").observe(latency["route_ms"] / 1000)
        return SearchOutcome(
            queries=queries,
            model_id=embedding.model_id,
            exif_gps=gps,
            results=[list(hits.hits) for response in responses for hits in response.results],
            coverage=merged_coverage([response.coverage for response in responses]),
            gallery_versions={c: v for response in responses for c, v in response.gallery_versions.items()},
            latency_ms=latency,
            rerank=params.rerank,
            calibration=calibration_for(embedding.model_id, self.calibrations),
            views=views,
        )

    def _views(self, uploads: list[Upload], files_per_query: int):
        """(views' pixels, views per query, the uploads standing for the queries, their EXIF positions)."""
        decoded = [decode_image(u.data, source=u.name, max_pixels=self.settings.max_pixels) for u in uploads]
        if files_per_query:
            queries = uploads[::files_per_query]
            gps = [image.exif_gps for image in decoded[::files_per_query]]
            return [image.pixels for image in decoded], [files_per_query] * len(queries), queries, gps
        pixels, views = cut_queries([image.pixels for image in decoded])
        return pixels, views, uploads, [image.exif_gps for image in decoded]


def merged_coverage(coverages: list[router_pb2.Coverage]) -> dict:
    """Several router answers' coverage as one: a city answered when it answered every request."""
    parts = [coverage_dict(coverage) for coverage in coverages]
    asked = list(dict.fromkeys(city for part in parts for city in part["asked"]))
    answered = [city for city in asked if all(city in part["answered"] for part in parts)]
    return {
        "asked": asked,
        "answered": answered,
        "failed": [failure for part in parts for failure in part["failed"]],
        "hedged": sum(part["hedged"] for part in parts),
    }


# -- saving ------------------------------------------------------------------------------------------------
async def save_predictions(
    gateway: Gateway,
    principal: Principal,
    outcome: SearchOutcome,
    params: SearchParams,
    folder: str | None = None,
    offset: int = 0,
):
    """Query images and top-N gallery images into one folder; ({(query, rank): url}, {query: url}, folder, ms)."""
    if params.save <= 0:
        return {}, {}, None, 0.0
    started = time.perf_counter()

    def save():
        name = folder or gateway.storage.new_folder(principal.user_id)
        saved, queries = {}, {}
        for index, (upload, hits) in enumerate(zip(outcome.queries, outcome.results)):
            queries[index] = gateway.storage.save_query(name, index + offset, upload.name, upload.data)
            for rank, hit in enumerate(hits[: params.save], start=1):
                url = gateway.storage.save_prediction(name, index + offset, rank, hit.item.image_path)
                if url:
                    saved[(index, rank)] = url
        return saved, queries, name

    saved, queries, name = await run_in_threadpool(save)
    return saved, queries, name, (time.perf_counter() - started) * 1000


# -- shaping -----------------------------------------------------------------------------------------------
def item_image_url(city: str, key: str) -> str:
    return f"/api/v1/gallery/{city}/items/image?key={quote(key, safe='')}"


def prediction_dict(
    rank: int, hit: common_pb2.Hit, confidence: int, saved_url: str | None, rerank: bool = False
) -> dict:
    item = hit.item
    poi = None
    metro = ""
    if item.poi_name:
        nearest = NearestPoi(item.poi_name, item.poi_kind, item.poi_distance_m)
        metro = nearest.label  # the library's "Porta Nuova a 1.25 Km"
        poi = {"name": item.poi_name, "kind": item.poi_kind, "distance_m": round(item.poi_distance_m, 1)}
    return {
        "rank": rank,
        "city": item.city,
        "confidence": confidence,
        "cropped_index": None if item.crop_index < 0 else item.crop_index,
        "date": item.date,
        "knn_d": round(float(hit.distance), 6),
        "lat": item.lat,
        "lng": item.lng,
        "metro": metro,
        "poi": poi,
        "pano_id": item.pano_id,
        "pano_path": Path(item.pano_path).name if item.pano_path else "",
        "url": saved_url or item_image_url(item.city, item.key),
        "saved": saved_url is not None,
        "item_key": item.key,
        "heading": None if math.isnan(item.heading) else item.heading,
        "gallery_version": hit.gallery_version,
        "rerank_score": round(float(hit.score), 4) if hit.reranked else None,
        "inliers": int(hit.inliers) if hit.reranked else None,
        # re-ranking asked: False where the city's gallery features were still being prepared (global order)
        "verified": hit.reranked if rerank else None,
        # sequence search: the score of the best line through the frames up to this one (vpr.sequence)
        "sequence_score": round(float(hit.sequence_score), 4) if hit.sequenced else None,
    }


def shape_results(outcome: SearchOutcome, saved: dict[tuple[int, int], str], saved_queries: dict[int, str]) -> list:
    """One entry per query: {"query", "no_match", "predictions", "coverage", "gallery_versions", "verification",
    "views"} (no_match: None for an uncalibrated model; verification: counts of verified and unverified
    predictions when re-ranking was asked, else None; views: how many views voted, with ranking=voting). A
    re-ranked sequence's predictions are ranked by their lines, which verification only fed: they carry no
    verification of their own (None), as in the library."""
    entries = []
    for index, hits in enumerate(outcome.results):
        rerank = outcome.rerank and not any(hit.sequenced for hit in hits)
        scores = hit_confidences(hits, outcome.calibration)
        query = {"id": index, "name": outcome.queries[index].name, "url": saved_queries.get(index)}
        gps = outcome.exif_gps[index] if index < len(outcome.exif_gps) else None
        if gps:
            query["exif_gps"] = {"lat": gps[0], "lng": gps[1]}
        predictions = [
            prediction_dict(rank, hit, score, saved.get((index, rank)), rerank)
            for rank, (hit, score) in enumerate(zip(hits, scores), start=1)
        ]
        verified = sum(1 for p in predictions if p["verified"])
        entries.append(
            {
                "query": query,
                "no_match": hit_no_match(hits, outcome.calibration),
                "predictions": predictions,
                "coverage": outcome.coverage,
                "gallery_versions": outcome.gallery_versions,
                "verification": ({"verified": verified, "unverified": len(predictions) - verified} if rerank else None),
                # ranking=voting: the views that voted (predictions then in vote order); None: distance order
                "views": outcome.views[index] if outcome.views else None,
            }
        )
    return entries


def thesis_entry(entry: dict) -> dict:
    """The thesis's shape (appendix B): strings where it shows strings, relative URLs."""
    predictions = []
    for p in entry["predictions"]:
        predictions.append(
            {
                "pano_path": p["pano_path"],
                "cropped_index": p["cropped_index"],
                "url": p["url"].lstrip("/"),
                "lat": f"{p['lat']:08.5f}",
                "lng": f"{p['lng']:08.5f}",
                "pano_id": str(p["pano_id"]),
                "year": p["date"],
                "date": p["date"],
                "knn_d": f"{p['knn_d']:.3f}",
                "confidence": p["confidence"],
                "metro": p["metro"],
                "city": p["city"],
            }
        )
    query = {"url": entry["query"]["url"] or "", "id": entry["query"]["id"]}
    return {"predictions": predictions, "query": query}


def top_predictions(entries: list[dict]) -> list[dict | None]:
    """Per query, the top-1 as the history keeps it."""
    tops = []
    for entry in entries:
        p = entry["predictions"][0] if entry["predictions"] else None
        tops.append(
            None
            if p is None
            else {
                k: p[k] for k in ("city", "lat", "lng", "pano_id", "cropped_index", "confidence", "knn_d", "item_key")
            }
        )
    return tops
