"""Search history: one row per search (sync, thesis or job), whatever its outcome. `record_search` blocks;
handlers await `keep_in_history`, which runs it in a thread."""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING

import sqlalchemy as sa
from starlette.concurrency import run_in_threadpool

from services.gateway.auth import Principal
from services.gateway.db import DATABASE_AWAY
from services.gateway.models import SearchRecord
from services.gateway.searching import SearchParams, Upload, top_predictions

log = logging.getLogger(__name__)

if TYPE_CHECKING:  # state.Gateway holds a JobRunner, which records searches: a cycle at run time
    from services.gateway.state import Gateway


def record_search(
    gateway: Gateway,
    principal: Principal,
    endpoint: str,
    params: SearchParams,
    uploads: list[Upload],
    latency_ms: float,
    *,
    entries: list[dict] | None = None,
    folder: str | None = None,
    error: str | None = None,
) -> int:
    parameters = {**params.to_record(), "files": [u.name for u in uploads]}
    with gateway.database.session() as db:
        row = SearchRecord(
            user_id=principal.user_id,
            created_at=gateway.clock(),
            endpoint=endpoint,
            parameters=parameters,
            num_queries=len(uploads) // (params.files_per_query or 1),  # tot_q: N files are one query
            latency_ms=round(latency_ms, 2),
            status="error" if error else "ok",
            error=error[:500] if error else None,
            top_prediction=top_predictions(entries) if entries is not None else None,
            saved_folder=folder,
        )
        db.add(row)
        db.flush()
        return row.id


def search_rows(db, user_id: int | None, limit: int) -> list[dict]:
    query = sa.select(SearchRecord).order_by(SearchRecord.created_at.desc(), SearchRecord.id.desc()).limit(limit)
    if user_id is not None:
        query = query.where(SearchRecord.user_id == user_id)
    return [search_dict(row) for row in db.scalars(query)]


def search_dict(row: SearchRecord) -> dict:
    return {
        "id": row.id,
        "user_id": row.user_id,
        "created_at": row.created_at.isoformat() + "Z",
        "endpoint": row.endpoint,
        "parameters": row.parameters,
        "num_queries": row.num_queries,
        "latency_ms": row.latency_ms,
        "status": row.status,
        "error": row.error,
        "top_prediction": row.top_prediction,
        "saved_url": f"predictions/{row.saved_folder}/" if row.saved_folder else None,
    }


async def keep_in_history(gateway, principal, endpoint, params, uploads, latency_ms, **outcome) -> int | None:
    """record_search off the event loop; None when the database is away: the answer (or the error) is ready,
    and a database restart costs its history line only, not the search."""
    try:
        return await run_in_threadpool(
            record_search, gateway, principal, endpoint, params, uploads, latency_ms, **outcome
        )
    except DATABASE_AWAY as error:
        log.warning("search not kept in the history (database unavailable): %s", str(error).splitlines()[0])
        return None
