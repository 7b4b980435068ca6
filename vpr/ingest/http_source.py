"""Ingest panoramas from a Street-View-like HTTP source into the local panorama-folder format.

Output: out_dir/panoramas/<pano_id>.jpg plus out_dir/panoramas.csv. The CSV is also the checkpoint:
a row is appended (and fsynced) only after its image is in place, so a run killed at any moment can be
restarted and ends with every panorama exactly once.
"""

from __future__ import annotations

import argparse
import csv
import io
import itertools
import json
import math
import os
import random
import re
import sys
import tempfile
import threading
import time
from concurrent.futures import FIRST_COMPLETED, ThreadPoolExecutor, wait
from dataclasses import dataclass, field
from email.utils import parsedate_to_datetime
from pathlib import Path

import httpx
from tqdm import tqdm

from vpr.errors import InputError
from vpr.geo import check_lat_lng

try:
    import fcntl
except ImportError:  # Windows: no advisory lock, concurrent runs into one folder are then the caller's problem
    fcntl = None

CSV_HEADER = ["pano_id", "path", "lat", "lng", "date", "city", "heading"]
# Ids become file names and URL path parts: no separators, no leading dot (that is our temp-file prefix).
_PANO_ID = re.compile(r"[A-Za-z0-9_-][A-Za-z0-9_.-]{0,255}")
_BACKOFF_BASE_S, _BACKOFF_CAP_S, _RETRY_AFTER_CAP_S = 0.2, 10.0, 60.0


@dataclass
class IngestSummary:
    fetched: int = 0
    skipped_already_done: int = 0
    failed: dict[str, str] = field(default_factory=dict)


class _PermanentError(Exception):
    """The server said no (4xx other than 429) or retries ran out: give up on this id, keep the run."""


class _RateLimiter:
    """Token bucket of size 1 shared by all threads: request starts are spaced 1/rate apart.

    Written here rather than taken from a library because it is ten lines and a new pinned dependency is not.
    Each caller reserves the next slot under the lock and sleeps outside it, so threads never queue on the lock.
    """

    def __init__(self, rate: float):
        self._interval, self._next, self._lock = 1.0 / rate, time.monotonic(), threading.Lock()

    def wait(self) -> None:
        with self._lock:
            now = time.monotonic()
            slot = max(now, self._next)
            self._next = slot + self._interval
        if slot > now:
            time.sleep(slot - now)


def _retry_after_s(response: httpx.Response) -> float | None:
    value = response.headers.get("Retry-After")
    if value is None:
        return None
    try:
        seconds = float(value)
    except ValueError:  # the other legal form is an HTTP date
        try:
            seconds = parsedate_to_datetime(value).timestamp() - time.time()
        except (TypeError, ValueError):
            return None
    return min(max(seconds, 0.0), _RETRY_AFTER_CAP_S)  # capped so one odd header can't park a thread for hours


def _get(client: httpx.Client, url: str, limiter: _RateLimiter, max_attempts: int) -> bytes:
    """GET with retries on 5xx / 429 / connection errors / timeouts; exponential backoff with full jitter."""
    last = "no attempt made"
    for attempt in range(1, max_attempts + 1):
        limiter.wait()  # every attempt counts against the rate, retries included
        delay = None
        try:
            response = client.get(url)
        except httpx.UnsupportedProtocol as exc:
            raise _PermanentError(f"{url}: {exc}") from None
        except httpx.RequestError as exc:  # connect/read errors, timeouts, dropped connections, bad bodies
            last = f"{type(exc).__name__}: {exc}"
        else:
            if response.status_code < 400:
                return response.content
            if response.status_code != 429 and response.status_code < 500:
                raise _PermanentError(f"HTTP {response.status_code} for {url}")
            last = f"HTTP {response.status_code}"
            delay = _retry_after_s(response) if response.status_code == 429 else None
        if attempt < max_attempts:
            if delay is None:
                delay = random.uniform(0, min(_BACKOFF_CAP_S, _BACKOFF_BASE_S * 2 ** (attempt - 1)))
            time.sleep(delay)
    raise _PermanentError(f"gave up on {url} after {max_attempts} attempts, last: {last}")


def _text(meta: dict, name: str, source: str, *, required: bool) -> str:
    value = meta.get(name)
    if value is None or value == "":
        if required:
            raise InputError("missing", source=source, field=name)
        return ""
    # A newline inside a quoted CSV field would defeat the partial-trailing-line repair on restart.
    if not isinstance(value, str) or any(c in value for c in "\r\n\0"):
        raise InputError(f"{value!r} is not a single-line string", source=source, field=name)
    return value


def _parse_metadata(pano_id: str, body: bytes, default_city: str | None) -> list[str]:
    """Validate one metadata record and turn it into a CSV row; InputError names the id and field."""
    source = f"pano {pano_id}"
    try:
        meta = json.loads(body)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"metadata is not JSON ({exc})", source=source) from None
    if not isinstance(meta, dict):
        raise InputError("metadata is not a JSON object", source=source)
    if meta.get("pano_id") not in (None, pano_id):
        raise InputError(f"record says {meta['pano_id']!r}", source=source, field="pano_id")
    for name in ("lat", "lng"):
        if meta.get(name) is None or isinstance(meta[name], bool):
            raise InputError(f"{meta.get(name)!r} is missing or not a number", source=source, field=name)
    lat, lng = check_lat_lng(meta["lat"], meta["lng"], source=source)
    date = _text(meta, "date", source, required=True)
    city = _text(meta, "city", source, required=False) or default_city or ""
    try:
        heading = float(0.0 if meta.get("heading") is None else meta["heading"])  # absent or null: 0
    except (TypeError, ValueError):
        heading = math.nan
    if not math.isfinite(heading):
        raise InputError(f"{meta.get('heading')!r} is not a finite number", source=source, field="heading")
    return [pano_id, f"panoramas/{pano_id}.jpg", repr(lat), repr(lng), date, city, repr(heading)]


def _fetch_one(pano_id, meta_tpl, image_tpl, pano_dir: Path, city, client, limiter, max_attempts) -> list[str]:
    """Fetch, validate and atomically store one panorama; return its CSV row (not yet written)."""
    if not _PANO_ID.fullmatch(pano_id):
        raise InputError(
            "not a safe id (letters, digits, _ - . and no leading dot)", source=repr(pano_id), field="pano_id"
        )
    row = _parse_metadata(pano_id, _get(client, meta_tpl.replace("{pano_id}", pano_id), limiter, max_attempts), city)
    image = _get(client, image_tpl.replace("{pano_id}", pano_id), limiter, max_attempts)
    if not image.startswith(b"\xff\xd8\xff"):  # JPEG magic; the folder format promises .jpg files
        raise InputError("image is not a JPEG", source=f"pano {pano_id}", field="image")
    fd, tmp = tempfile.mkstemp(dir=pano_dir, prefix=f".{pano_id}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(image)
            f.flush()
            os.fsync(f.fileno())  # data on disk before the CSV row that vouches for it (power loss, not just kill)
        os.replace(tmp, pano_dir / f"{pano_id}.jpg")  # readers see the old file or the whole new one, never half
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return row


def _open_checkpoint(csv_path: Path):
    """Open (creating) the CSV for appending, lock it, drop a torn trailing line; return (file, finished ids)."""
    f = open(csv_path, "a+b")
    if fcntl is not None:
        try:  # a second run appending to the same CSV could duplicate rows: refuse instead
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.close()
            raise InputError("another ingest is writing this folder", source=str(csv_path)) from None
    f.seek(0)
    data = f.read()
    complete = data[: data.rfind(b"\n") + 1]  # a kill mid-append leaves a line without its newline
    if len(complete) != len(data):
        f.truncate(len(complete))
    if not complete:
        _append(f, CSV_HEADER)
        return f, set()
    rows = list(csv.reader(io.StringIO(complete.decode("utf-8"))))
    if rows[0] != CSV_HEADER:
        f.close()
        raise InputError(f"header is {rows[0]}, expected {CSV_HEADER}", source=str(csv_path), line=1)
    return f, {row[0] for row in rows[1:] if row}


def _append(f, row: list[str]) -> None:
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\n").writerow(row)
    f.write(buf.getvalue().encode("utf-8"))  # O_APPEND: always at the end, even after truncate
    f.flush()
    os.fsync(f.fileno())


def fetch_http_panoramas(
    pano_ids,
    metadata_url_template: str,
    image_url_template: str,
    out_dir,
    *,
    city: str | None = None,
    workers: int = 4,
    max_requests_per_s: float = 20.0,
    max_attempts: int = 6,
    timeout_s: float = 10.0,
    progress: bool = False,
) -> IngestSummary:
    """Fetch every id not already in out_dir/panoramas.csv. Bad records and failed ids end up in .failed."""
    for name, tpl in (("metadata_url_template", metadata_url_template), ("image_url_template", image_url_template)):
        if "{pano_id}" not in tpl:
            raise InputError(f"{tpl!r} has no {{pano_id}} placeholder", field=name)
    for name, value in (
        ("workers", workers),
        ("max_requests_per_s", max_requests_per_s),
        ("max_attempts", max_attempts),
        ("timeout_s", timeout_s),
    ):
        if not value > 0:
            raise InputError(f"{value!r} must be positive", field=name)
    out_dir = Path(out_dir)
    pano_dir = out_dir / "panoramas"
    pano_dir.mkdir(parents=True, exist_ok=True)
    ids = list(dict.fromkeys(str(i) for i in pano_ids))  # duplicates in the input must not become duplicate rows
    csv_file, done = _open_checkpoint(out_dir / "panoramas.csv")
    summary = IngestSummary(skipped_already_done=sum(i in done for i in ids))
    todo = iter([i for i in ids if i not in done])
    limiter = _RateLimiter(max_requests_per_s)
    limits = httpx.Limits(max_connections=workers, max_keepalive_connections=workers)
    with (
        csv_file,
        httpx.Client(timeout=timeout_s, limits=limits, follow_redirects=True) as client,
        tqdm(total=len(ids), initial=summary.skipped_already_done, disable=not progress, unit="pano") as bar,
        ThreadPoolExecutor(max_workers=workers, thread_name_prefix="http-ingest") as pool,
    ):
        for stray in pano_dir.glob(".*.tmp"):  # temp images of a killed run; the lock says no one else owns them
            stray.unlink()
        pending: dict = {}
        try:
            while True:
                # A bounded window of futures, so a million-id list doesn't become a million futures up front.
                for pid in itertools.islice(todo, 4 * workers - len(pending)):
                    pending[
                        pool.submit(
                            _fetch_one,
                            pid,
                            metadata_url_template,
                            image_url_template,
                            pano_dir,
                            city,
                            client,
                            limiter,
                            max_attempts,
                        )
                    ] = pid
                if not pending:
                    break
                finished, _ = wait(pending, return_when=FIRST_COMPLETED)
                for future in finished:
                    pid = pending.pop(future)
                    try:
                        row = future.result()
                    except (InputError, _PermanentError) as exc:
                        summary.failed[pid] = str(exc)
                    else:  # only this (main) thread appends, so rows never interleave
                        _append(csv_file, row)
                        summary.fetched += 1
                    bar.update(1)
                    bar.set_postfix(failed=len(summary.failed), refresh=False)
        except BaseException:  # disk full, Ctrl-C: stop queued work instead of draining it
            pool.shutdown(wait=True, cancel_futures=True)
            raise
    return summary


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m vpr.ingest.http_source", description=__doc__.splitlines()[0])
    parser.add_argument("--ids-file", required=True, help="one pano id per line; blank lines and # comments skipped")
    parser.add_argument("--metadata-url", required=True, help="template with {pano_id}, returns JSON")
    parser.add_argument("--image-url", required=True, help="template with {pano_id}, returns a JPEG")
    parser.add_argument("--out", required=True, help="output folder (panoramas/ and panoramas.csv)")
    parser.add_argument("--city", help="city for records whose metadata has none")
    parser.add_argument("--workers", type=int, default=4)
    parser.add_argument("--rate", type=float, default=20.0, help="max requests per second, all threads together")
    parser.add_argument("--max-attempts", type=int, default=6)
    parser.add_argument("--timeout", type=float, default=10.0, help="seconds per request")
    parser.add_argument("--progress", action="store_true", help="show a progress bar")
    args = parser.parse_args(argv)
    try:
        lines = Path(args.ids_file).read_text(encoding="utf-8").splitlines()
        ids = [s for s in (line.split("#", 1)[0].strip() for line in lines) if s]
        summary = fetch_http_panoramas(
            ids,
            args.metadata_url,
            args.image_url,
            args.out,
            city=args.city,
            workers=args.workers,
            max_requests_per_s=args.rate,
            max_attempts=args.max_attempts,
            timeout_s=args.timeout,
            progress=args.progress,
        )
    except (OSError, InputError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"fetched {summary.fetched}, already done {summary.skipped_already_done}, failed {len(summary.failed)}")
    for pid, reason in summary.failed.items():
        print(f"failed {pid}: {reason}", file=sys.stderr)
    return 1 if summary.failed else 0


if __name__ == "__main__":
    sys.exit(main())
