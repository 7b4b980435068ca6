"""Search endpoints: POST /api/v1/search (sync or `async=true` job), its job polling, the thesis-compatible
POST /api/v1/searchengine/search/uploadAndProcessSet, and saved predictions served back to their owner.

Both search endpoints read the (lenient) query string and the form, form values winning, so every
parameter may come in either; they differ only in the response shape.
"""

from __future__ import annotations

import logging
import time

from fastapi import APIRouter, Depends, Request
from fastapi.responses import FileResponse, JSONResponse
from starlette.concurrency import run_in_threadpool

from services.gateway.auth import Principal
from services.gateway.deps import CallerDep, GatewayDep, current_principal
from services.gateway.errors import ApiError
from services.gateway.forms import multipart_body, values_and_files
from services.gateway.history import keep_in_history
from services.gateway.metrics import SEARCHES
from services.gateway.searching import (
    SearchParams,
    Upload,
    parse_search_params,
    read_uploads,
    save_predictions,
    shape_results,
    thesis_entry,
    with_tot_q,
)
from services.gateway.state import Gateway
from vpr.panorama import PanoramaConfig
from vpr.pixels import TINY_LONG_SIDE
from vpr.sequence import DEFAULT_LENGTH, DEFAULT_MAX_SPEED, DEFAULT_MIN_SPEED, DEFAULT_PIXEL_WEIGHT, MAX_LENGTH
from vpr.views import PHOTO_VIEW_WIDTH, PHOTO_VIEWS
from vpr.voting import RANKINGS

log = logging.getLogger(__name__)

router = APIRouter(dependencies=[Depends(current_principal)], tags=["search"])

V1_FILE_FIELDS = ("files", "files[]", "file", "file[]")
PARAMETERS = {
    "num_preds_per_query": ("integer", "top-k per query (synonym num_predictions; this one wins)"),
    "num_predictions": ("integer", "synonym of num_preds_per_query"),
    "num_preds_to_save": ("integer", "how many predictions per query to save under predictions/<uid>_<time>/"),
    "precision": ("integer", "0 (fastest) to 5 (most accurate)"),
    "center_lat": ("number", "search circle centre; empty counts as absent"),
    "center_lng": ("number", "search circle centre; empty counts as absent"),
    "radius": ("number", "search circle radius in metres; applies only with both coordinates"),
    "cities": ("string", "restrict to these cities (repeat, or comma-separated)"),
    "rerank": ("string", "on/off: re-rank the top candidates by spatial verification of local features"),
    "ranking": (
        "string",
        f"distance (default) or voting: each image is cut into views (a 2:1 panorama into its {PanoramaConfig().crop_count} "
        f"gnomonic crops, a photo into {PHOTO_VIEWS} crops of {PHOTO_VIEW_WIDTH:.0%} of its width), each view votes for "
        "the places in its top-k, places rank by votes then best distance, each reported by its best hit (vote "
        "order, not ascending distance); not with sequence. Empty counts as absent",
        (*RANKINGS, ""),
    ),
    "sequence": (
        "boolean",
        "true: the files are the ordered frames of one drive or video (up to the gateway's max_sequence_files, "
        "1000 by default), searched as a sequence (each frame by "
        "the best line through it and the frames before it; predictions carry sequence_score); with rerank, each "
        "frame's candidates are spatially verified first and their inliers weigh in the lines",
    ),
    "sequence_length": ("integer", f"frames per sequence window, 1 to {MAX_LENGTH} (default {DEFAULT_LENGTH})"),
    "min_speed": ("number", f"slowest gallery places per frame the sequence follows (default {DEFAULT_MIN_SPEED:g})"),
    "max_speed": ("number", f"fastest gallery places per frame the sequence follows (default {DEFAULT_MAX_SPEED:g})"),
    "pixels": (
        "string",
        "auto (default), on, off: with sequence, also compare raw pixels (patch-normalised 64×32 grey) against a "
        f"gallery built from tiny images; auto does when every frame's long side is at most {TINY_LONG_SIDE} px",
    ),
    "pixel_weight": (
        "number",
        f"the pixels' share of the difference matrix, more than 0 to 1 (1: pixels alone; default "
        f"{DEFAULT_PIXEL_WEIGHT:g}, chosen on Gardens Point)",
    ),
}


def _server_timing(latency: dict[str, float]) -> str:
    return ", ".join(f"{name.removesuffix('_ms')};dur={value:.1f}" for name, value in latency.items())


async def run_search(
    gateway: Gateway, principal: Principal, uploads: list[Upload], params: SearchParams, endpoint: str
) -> tuple[list[dict], dict, int]:
    """Search, save, log history. Returns (entries, latency per tier, history id)."""
    started = time.perf_counter()
    try:
        outcome = await gateway.engine.search(uploads, params)
        saved, saved_queries, folder, save_ms = await save_predictions(gateway, principal, outcome, params)
        if save_ms:
            outcome.latency_ms["save_ms"] = save_ms
        entries = shape_results(outcome, saved, saved_queries)
    except ApiError as error:
        SEARCHES.labels(endpoint, "error").inc()
        await keep_in_history(
            gateway, principal, endpoint, params, uploads, (time.perf_counter() - started) * 1000, error=error.message
        )
        raise
    latency = {**outcome.latency_ms, "total_ms": (time.perf_counter() - started) * 1000}
    latency = {name: round(value, 2) for name, value in latency.items()}
    search_id = await keep_in_history(
        gateway, principal, endpoint, params, uploads, latency["total_ms"], entries=entries, folder=folder
    )
    SEARCHES.labels(endpoint, "ok").inc()
    return entries, latency, search_id


@router.post(
    "/api/v1/search",
    summary="Search 1..N images (multipart `files`); `async=true` runs it as a job",
    openapi_extra=multipart_body("files", {**PARAMETERS, "async": ("boolean", "run as a job, poll it")}),
)
async def search(request: Request, principal: CallerDep, gateway: GatewayDep):
    values, files = await values_and_files(request, gateway.settings, V1_FILE_FIELDS)
    params = parse_search_params(values, gateway.settings)
    asynchronous = (values.get("async", [""])[-1] or "").strip().lower()
    if asynchronous not in ("", "0", "1", "true", "false", "on", "off", "yes", "no"):
        raise ApiError(400, f"{asynchronous!r} is not allowed; allowed: true, false", field="async")
    uploads = await read_uploads(files, gateway.settings, params.sequence is not None)
    if asynchronous in ("1", "true", "on", "yes"):
        if params.sequence is not None:  # a job answers image by image; a sequence's frames go together
            raise ApiError(400, "a sequence search runs synchronously; allowed: async=false", field="async")
        job = await gateway.jobs.start(principal, uploads, params)
        return JSONResponse(job, status_code=202, headers={"Location": job["poll"]})
    entries, latency, search_id = await run_search(gateway, principal, uploads, params, "v1")
    return JSONResponse(
        {"search_id": search_id, "results": entries, "latency_ms": latency, "parameters": params.to_record()},
        headers={"Server-Timing": _server_timing(latency)},
    )


@router.get("/api/v1/search/jobs/{job_id}", summary="An async search's per-image progress and results")
async def job_status(job_id: str, principal: CallerDep, gateway: GatewayDep):
    return await run_in_threadpool(gateway.jobs.status, job_id, principal)


@router.post(
    "/api/v1/searchengine/search/uploadAndProcessSet",
    summary="The thesis's endpoint (appendix B): file[]/files[], uid, apiKey; a JSON list back",
    openapi_extra=multipart_body(
        "file[]",
        {
            **PARAMETERS,
            "uid": ("integer", "the API key owner's user id (403 otherwise)"),
            "tot_q": (
                "integer",
                "with ranking=voting: N > 1 makes each N consecutive files the views of one place (one result "
                "per N files; N must divide the file count); otherwise informational and ignored",
            ),
            "apiKey": ("string", "API key (or APIKey)"),
        },
    ),
)
async def upload_and_process_set(request: Request, principal: CallerDep, gateway: GatewayDep):
    values, files = await values_and_files(request, gateway.settings, ("file[]", "files[]", "file", "files"))
    uid = (values.get("uid", [""])[-1] or "").strip()
    if uid:
        if not uid.isdigit():
            raise ApiError(400, f"{uid!r} is not a user id (a positive integer)", field="uid")
        if int(uid) != principal.user_id:
            raise ApiError(403, f"uid {uid} is not the owner of this API key", field="uid")
    params = parse_search_params(values, gateway.settings)
    uploads = await read_uploads(files, gateway.settings, params.sequence is not None)
    params = with_tot_q(params, values.get("tot_q", [""])[-1], len(uploads))
    entries, latency, _ = await run_search(gateway, principal, uploads, params, "thesis")
    return JSONResponse([thesis_entry(entry) for entry in entries], headers={"Server-Timing": _server_timing(latency)})


@router.get(
    "/predictions/{folder}/{name}",
    summary="A saved query or prediction image (owner or admin)",
    tags=["saved predictions"],
)
async def saved_prediction(folder: str, name: str, principal: CallerDep, gateway: GatewayDep):
    path = gateway.storage.resolve(folder, name, principal.user_id, principal.is_admin)
    return FileResponse(path, headers={"Cache-Control": "private, max-age=3600"})
