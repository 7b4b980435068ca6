"""Gallery refresh: bring a city up to date with the HTTP source it is ingested from.

A city's source (`GallerySource`: where to list its panoramas, the ingest's metadata and image URL
templates, the ingest's settings) is stored beside its versions, in `<store>/<city>/source.json`. A refresh
(`refresh`, `vpr gallery refresh CITY`):

1. lists the source: one panorama per line, `pano_id` or `pano_id,date` (blank lines and # comments
   skipped), from an http(s) URL or a file;
2. fetches, through the resumable HTTP ingest (vpr.ingest.http_source), the panoramas the gallery lacks and
   those listed with a later date than the gallery's capture of the same id;
3. keeps each place's newest capture: a fetched panorama is added unless the gallery, or another fetched
   one, holds a later capture of its id or within `REPLACE_WITHIN_M`; an added one retires the gallery's
   capture of its id and every gallery panorama within `REPLACE_WITHIN_M` that is not later (so a retired
   panorama that the source still lists never comes back);
4. publishes all of it as one new version, embedding only the added panoramas' crops, and, with a router,
   returns once every replica of the city serves it.

Each refresh works in its own folder, `<store>/<city>/refresh/<digest of the fetched ids>/`, where the
panoramas and their crops stay for as long as a version lists them: a new capture under an old id gets new
files, so the version still serving never sees its images change. A refresh killed at any point leaves the
published version serving (the store publishes atomically), and the next one resumes its downloads.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np

from vpr.datasets import read_panorama_metadata
from vpr.errors import InputError, NotFoundError
from vpr.geo import haversine_m
from vpr.ingest.http_source import fetch_http_panoramas

SOURCE_FILE = "source.json"
REPLACE_WITHIN_M = 5.0  # a new panorama this close to an older one shows the same place: it replaces it


@dataclass(frozen=True)
class GallerySource:
    ids: str  # http(s) URL or file path listing the source's panoramas: "pano_id[,date]" per line
    metadata_url: str  # template with {pano_id}, returning the panorama's JSON metadata
    image_url: str  # template with {pano_id}, returning the panorama
    workers: int = 4
    rate: float = 20.0  # max requests per second, all workers together
    timeout_s: float = 10.0

    def __post_init__(self):
        for name in ("metadata_url", "image_url"):
            value = getattr(self, name)
            if "{pano_id}" not in value or not value.startswith(("http://", "https://")):
                raise InputError(f"{name} must be an http(s) URL template with {{pano_id}}, got {value!r}", field=name)
        if not self.ids:
            raise InputError("ids must name the source's listing (a URL or a file)", field="ids")
        if self.workers < 1 or not self.rate > 0 or not self.timeout_s > 0:
            raise InputError("workers must be >= 1, rate and timeout_s > 0", field="workers")

    @classmethod
    def from_dict(cls, data: dict, where: str) -> GallerySource:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise InputError(f"{where}: unknown key {unknown[0]!r}; known: {', '.join(sorted(known))}", field="source")
        try:
            return cls(**data)
        except TypeError as error:
            raise InputError(f"{where}: {error}", field="source") from None


def write_source(store, city: str, source: GallerySource) -> Path:
    """Store `source` as `city`'s (the city must exist); atomic, so a reader sees the old or the new one."""
    store.manifest(city)  # NotFoundError naming the city when it has no gallery
    path = store.city_dir(city) / SOURCE_FILE
    temporary = path.with_name(f".{SOURCE_FILE}.{os.getpid()}.tmp")
    temporary.write_text(json.dumps(dataclasses.asdict(source), indent=1) + "\n")
    os.replace(temporary, path)
    return path


def read_source(store, city: str) -> GallerySource:
    path = store.city_dir(city) / SOURCE_FILE
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise NotFoundError(
            f"city {city!r} has no source to refresh from: set one with `vpr gallery source {city} --ids ... "
            "--metadata-url ... --image-url ...`",
            field="city",
        ) from None
    except json.JSONDecodeError as error:
        raise InputError(f"{path} is not JSON: {error}", field="source") from None
    return GallerySource.from_dict(data, str(path))


def list_source(source: GallerySource) -> list[tuple[str, str]]:
    """(pano_id, date or "") per listed panorama, in the listing's order, each id once (its last line)."""
    if source.ids.startswith(("http://", "https://")):
        try:
            response = httpx.get(source.ids, timeout=source.timeout_s, follow_redirects=True)
        except httpx.HTTPError as error:
            raise InputError(f"listing {source.ids} could not be read: {error!r}", field="ids") from None
        if response.status_code != 200:
            raise InputError(f"listing {source.ids} answered HTTP {response.status_code}", field="ids")
        text = response.text
    else:
        try:
            text = Path(source.ids).read_text()
        except FileNotFoundError:
            raise NotFoundError(f"listing file {source.ids} does not exist", field="ids") from None
    listed: dict[str, str] = {}
    for number, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        pano_id, _, date = (part.strip() for part in line.partition(","))
        if not pano_id or "," in date:
            raise InputError(f"listing {source.ids} line {number}: expected pano_id[,date], got {line!r}", field="ids")
        listed[pano_id] = date
    return list(listed.items())


@dataclass
class RefreshReport:
    city: str
    listed: int
    fetched: int = 0
    added: list[str] = field(default_factory=list)  # panorama ids of the new version that are new captures
    retired: list[str] = field(default_factory=list)  # panorama ids of the old version it no longer holds
    failed: dict[str, str] = field(default_factory=dict)  # pano_id -> why the ingest gave up on it
    version: str | None = None  # the published version; None when nothing was new
    seconds: float = 0.0


def _panoramas(gallery) -> dict[str, tuple[str, float, float]]:
    """pano_id -> (date, lat, lng) of a gallery version's panoramas (from their crops' items)."""
    items = gallery.items
    ids = items.column("pano_id").to_pylist()
    dates = items.column("date").to_pylist()
    lat, lng = items.lat, items.lng
    out: dict[str, tuple[str, float, float]] = {}
    for i, pano_id in enumerate(ids):
        if pano_id and pano_id not in out:
            out[pano_id] = (dates[i] or "", float(lat[i]), float(lng[i]))
    return out


def _newest_per_place(fetched, current: dict[str, tuple[str, float, float]]) -> tuple[list, set[str]]:
    """(the fetched captures to add, the current panoramas they retire). A place keeps its newest capture:
    a fetched one is added unless the gallery holds a later one of its id, or a later one (under any id)
    within REPLACE_WITHIN_M, or a later fetched one lies that close; an added capture retires the gallery's
    capture of its id and every gallery panorama within REPLACE_WITHIN_M that is not later."""
    # One distance scan over the city's panoramas per capture: fine for the thousands of a refresh against
    # a city of 10^5 panoramas; a country-scale refresh would look them up in the gallery's geo-cells.
    ids = list(current)
    dates = np.array([current[i][0] for i in ids], dtype=object)
    lat = np.array([current[i][1] for i in ids])
    lng = np.array([current[i][2] for i in ids])
    added, retired = [], set()
    for record in sorted(fetched, key=lambda r: r.date or "", reverse=True):  # newest first
        date = record.date or ""
        if record.pano_id in current and current[record.pano_id][0] >= date:
            continue
        near = np.flatnonzero(haversine_m(record.lat, record.lng, lat, lng) <= REPLACE_WITHIN_M) if ids else []
        if any(dates[i] > date for i in near if ids[i] != record.pano_id):
            continue  # the gallery has a later capture of this place
        if any(float(haversine_m(record.lat, record.lng, r.lat, r.lng)) <= REPLACE_WITHIN_M for r in added):
            continue  # a later fetched capture of this place is added instead
        added.append(record)
        retired.update(ids[i] for i in near)
        if record.pano_id in current:
            retired.add(record.pano_id)
    return added, retired


def refresh(api, city: str) -> RefreshReport:
    """One refresh of `city` from its stored source through `api` (a vpr.api.VPR: its store, embedder and,
    when it has one, the router whose shards must serve the new version before this returns)."""
    started = time.monotonic()
    source = read_source(api.store, city)
    current = _panoramas(api.store.open(city))
    listed = list_source(source)
    wanted = [pano_id for pano_id, date in listed if pano_id not in current or date > current[pano_id][0]]
    report = RefreshReport(city, listed=len(listed))
    if not wanted:
        report.seconds = time.monotonic() - started
        return report
    digest = hashlib.sha256("\n".join(sorted(wanted)).encode()).hexdigest()[:16]
    work = api.store.city_dir(city) / "refresh" / digest
    summary = fetch_http_panoramas(
        wanted,
        source.metadata_url,
        source.image_url,
        work,
        city=city,
        workers=source.workers,
        max_requests_per_s=source.rate,
        timeout_s=source.timeout_s,
        progress=api.progress,
    )
    report.failed = dict(summary.failed)
    fetched = read_panorama_metadata(work / "panoramas.csv", city) if (work / "panoramas.csv").exists() else []
    asked = set(wanted)
    fetched = [r for r in fetched if r.pano_id in asked and r.pano_id not in report.failed]
    report.fetched = len(fetched)
    # The listing's date is a hint; the metadata's decides.
    news, retired = _newest_per_place(fetched, current)
    if news:
        records = api.crop(news, work, city)
        built = api.build(city, records, add=True, retire=sorted(retired))
        report.version = built.version
        report.added = sorted(r.pano_id for r in news)
        report.retired = sorted(retired)
    report.seconds = time.monotonic() - started
    return report
