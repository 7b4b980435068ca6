"""Async batch searches: `async=true` answers 202 with a job id at once; the images are searched one by one
and the job row (in the database, so any replica answers the polls) gains a result per image.

A job runs in the replica that accepted it. If that replica dies, the row stops moving: a poll then
reports it `lost` once `job_stale_s` passed without progress, rather than `running` forever.
"""

from __future__ import annotations

import asyncio
import logging
import re
import time
import uuid
from datetime import timedelta
from typing import TYPE_CHECKING

from starlette.concurrency import run_in_threadpool

from services.gateway.errors import ApiError
from services.gateway.history import keep_in_history
from services.gateway.metrics import SEARCHES
from services.gateway.models import SearchJob, SearchRecord
from services.gateway.searching import save_predictions, shape_results

if TYPE_CHECKING:  # state.Gateway holds a JobRunner: imported at run time it would be a cycle
    from services.gateway.state import Gateway

log = logging.getLogger(__name__)

JOB_ID = re.compile(r"[0-9a-f]{32}")  # uuid4().hex, as start() names a job


class JobRunner:
    def __init__(self, gateway: Gateway):
        self.gateway = gateway
        self._tasks: set[asyncio.Task] = set()  # strong references: the loop keeps only weak ones

    async def start(self, principal, uploads, params) -> dict:
        gateway = self.gateway
        job_id = uuid.uuid4().hex

        def create():
            now = gateway.clock()
            with gateway.database.session() as db:
                db.add(
                    SearchJob(
                        id=job_id,
                        user_id=principal.user_id,
                        created_at=now,
                        updated_at=now,
                        status="queued",
                        total=len(uploads),
                        done=0,
                        results=[],
                    )
                )

        await run_in_threadpool(create)
        task = asyncio.create_task(self._run(job_id, principal, uploads, params), name=f"search job {job_id}")
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)
        return {"job_id": job_id, "status": "queued", "total": len(uploads), "poll": f"/api/v1/search/jobs/{job_id}"}

    def _update(self, job_id: str, **fields) -> None:
        with self.gateway.database.session() as db:
            job = db.get(SearchJob, job_id)
            for name, value in fields.items():
                setattr(job, name, value)
            job.updated_at = self.gateway.clock()

    async def _run(self, job_id: str, principal, uploads, params) -> None:
        gateway = self.gateway
        started = time.perf_counter()
        results: list[dict] = []
        folder = None
        try:
            await run_in_threadpool(self._update, job_id, status="running")
            for index, upload in enumerate(uploads):
                outcome = await gateway.engine.search([upload], params)
                if params.save and folder is None:
                    folder = await run_in_threadpool(gateway.storage.new_folder, principal.user_id)
                saved, queries, _, _ = await save_predictions(gateway, principal, outcome, params, folder, index)
                [entry] = shape_results(outcome, saved, queries)
                entry["query"]["id"] = index
                entry["latency_ms"] = {k: round(v, 2) for k, v in outcome.latency_ms.items()}
                results.append(entry)
                await run_in_threadpool(self._update, job_id, done=index + 1, results=list(results))
            search_id = await keep_in_history(
                gateway,
                principal,
                "job",
                params,
                uploads,
                (time.perf_counter() - started) * 1000,
                entries=results,
                folder=folder,
            )
            await run_in_threadpool(self._update, job_id, status="done", search_id=search_id)
            SEARCHES.labels("job", "ok").inc()
        except asyncio.CancelledError:
            await run_in_threadpool(self._update, job_id, status="failed", error="the gateway stopped")
            raise
        except Exception as error:  # noqa: BLE001 - a job's failure is reported in its row, not lost in a task
            message = error.message if isinstance(error, ApiError) else f"internal error ({type(error).__name__})"
            if not isinstance(error, ApiError):
                log.exception("search job %s failed", job_id)
            SEARCHES.labels("job", "error").inc()
            await keep_in_history(
                gateway, principal, "job", params, uploads, (time.perf_counter() - started) * 1000, error=message
            )
            await run_in_threadpool(self._update, job_id, status="failed", error=message[:500])

    def status(self, job_id: str, principal) -> dict:
        with self.gateway.database.session() as db:
            # Only a name start() could have made reaches the database: PostgreSQL refuses a NUL in text
            # with an error of its own, which would be a 500 rather than this 404.
            job = db.get(SearchJob, job_id) if JOB_ID.fullmatch(job_id) else None
            if job is None or (job.user_id != principal.user_id and not principal.is_admin):
                raise ApiError(404, "no such job", field="job_id")
            status = job.status
            stale = self.gateway.clock() - job.updated_at > timedelta(seconds=self.gateway.settings.job_stale_s)
            if status in ("queued", "running") and stale:
                status = "lost"
            record = db.get(SearchRecord, job.search_id) if job.search_id else None
            return {
                "job_id": job.id,
                "status": status,
                "total": job.total,
                "done": job.done,
                "progress": round(job.done / job.total, 4) if job.total else 1.0,
                "results": job.results,
                "error": job.error if status != "lost" else "the gateway running this job stopped answering",
                "search_id": job.search_id,
                # the finished search's parameters (circle, k, ...): a results link redraws the circle
                "parameters": record.parameters if record is not None else None,
            }

    async def close(self) -> None:
        for task in list(self._tasks):
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
