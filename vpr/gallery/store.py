"""The gallery store: one folder per city, one immutable folder per version, published atomically.

    <root>/<city>/CURRENT                 the published version's name (replaced atomically)
    <root>/<city>/versions/v000003/       manifest.json, items.jsonl, descriptors.npy, index.faiss[, pois.csv]

A build writes a new version into a temporary folder, renames it into place, then swaps
CURRENT: a build killed at any point leaves the last good version published. Builds are
incremental: descriptors of items already in the published version (same model id) are
reused, so only new items go through the model.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import re
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import faiss
import numpy as np

from vpr.datasets import ImageRecord
from vpr.errors import CorruptFileError, InputError, ModelMismatchError, NotFoundError
from vpr.gallery.cells import GeoCells
from vpr.gallery.index import build_index, search
from vpr.poi import PoiTable, read_pois, write_pois

log = logging.getLogger(__name__)

CITY_NAME = re.compile(r"^[a-z0-9][a-z0-9_-]{0,63}$")
VERSION_NAME = re.compile(r"^v\d{6}$")
DEFAULT_KEEP = 3


def check_city(city: str) -> str:
    # fullmatch: `$` in match() also accepts a trailing newline, and "turin\n" would name another folder
    if not isinstance(city, str) or not CITY_NAME.fullmatch(city):
        raise InputError(
            f"{city!r} is not a valid city name (lowercase letters, digits, '-' or '_', at most 64 characters)",
            field="city",
        )
    return city


def _fsync_write(path: Path, data: bytes) -> None:
    with open(path, "wb") as handle:
        handle.write(data)
        handle.flush()
        os.fsync(handle.fileno())


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


@dataclass(frozen=True)
class BuildReport:
    city: str
    version: str
    count: int
    embedded: int  # items that went through the model in this build
    reused: int  # items whose descriptors came from the previous version
    removed: int
    seconds: float


def read_manifest(folder: Path) -> dict:
    """A version's manifest, checked for the keys every reader needs (items and index are not read)."""
    path = folder / "manifest.json"
    try:
        manifest = json.loads(path.read_text())
    except FileNotFoundError:
        raise NotFoundError("gallery version has no manifest", source=str(path)) from None
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise CorruptFileError(f"manifest is not valid JSON ({error})", source=str(path)) from None
    if not isinstance(manifest, dict):
        raise CorruptFileError(f"manifest is a JSON {type(manifest).__name__}, not an object", source=str(path))
    for key in ("city", "version", "model_id", "descriptor_dim", "count", "files"):
        if key not in manifest:
            raise CorruptFileError("manifest lacks this key", source=str(path), field=key)
    return manifest


class GalleryVersion:
    """A published, immutable version of one city's gallery, loaded for search."""

    def __init__(self, folder: Path):
        self.folder = folder
        self.manifest = read_manifest(folder)
        self.city: str = self.manifest["city"]
        self.version: str = self.manifest["version"]
        self.model_id: str = self.manifest["model_id"]
        self.items = self._read_items()
        self.lat = np.array([item["lat"] for item in self.items], np.float64)
        self.lng = np.array([item["lng"] for item in self.items], np.float64)
        self.cells = GeoCells(self.lat, self.lng)
        self.index = self._read_index()
        pois = folder / "pois.csv"
        self.pois = read_pois(pois) if pois.exists() else PoiTable([], [], np.zeros(0), np.zeros(0))

    def _checked(self, name: str) -> Path:
        path = self.folder / name
        if not path.exists():
            raise CorruptFileError("file is missing from the gallery version", source=str(path))
        if _sha256(path) != self.manifest["files"][name]:
            raise CorruptFileError("checksum does not match the manifest (corrupt or truncated)", source=str(path))
        return path

    def _read_items(self) -> list[dict]:
        path = self._checked("items.jsonl")
        items = [json.loads(line) for line in path.read_text().splitlines() if line]
        if len(items) != self.manifest["count"]:
            raise CorruptFileError(f"{len(items)} items, manifest says {self.manifest['count']}", source=str(path))
        return items

    def _read_index(self) -> faiss.Index:
        path = self._checked("index.faiss")
        try:
            index = faiss.read_index(str(path))
        except RuntimeError as error:
            raise CorruptFileError(
                f"faiss cannot read the index ({str(error).splitlines()[0]})", source=str(path)
            ) from None
        if index.ntotal != len(self.items) or index.d != self.manifest["descriptor_dim"]:
            raise CorruptFileError(
                f"index holds {index.ntotal}×{index.d}, manifest says "
                f"{len(self.items)}×{self.manifest['descriptor_dim']}",
                source=str(path),
            )
        return index

    def descriptors(self) -> np.ndarray:
        """Stored descriptors (N, D); read only when a rebuild reuses them."""
        path = self._checked("descriptors.npy")
        try:
            return np.load(path)
        except ValueError as error:
            raise CorruptFileError(f"cannot read descriptors ({error})", source=str(path)) from None

    @property
    def memory_bytes(self) -> int:
        return int(faiss.serialize_index(self.index).nbytes) if self.index.ntotal < 2_000_000 else -1

    def bounding_box(self) -> dict:
        return self.manifest["bbox"]

    def check_model(self, model_id: str) -> None:
        if model_id != self.model_id:
            raise ModelMismatchError(
                f"descriptors come from model {model_id}, the {self.city} gallery "
                f"{self.version} was built with {self.model_id}",
                field="model_id",
            )

    def search(
        self,
        queries: np.ndarray,
        k: int,
        model_id: str,
        *,
        center: tuple[float, float] | None = None,
        radius_m: float | None = None,
        precision: int = 5,
    ) -> list[list[tuple[float, int]]]:
        """Per query, [(distance, position), ...] ascending. Refuses descriptors of another model."""
        self.check_model(model_id)
        queries = np.atleast_2d(np.asarray(queries, np.float32))
        if queries.shape[1] != self.index.d:
            raise InputError(
                f"descriptor dim {queries.shape[1]}, the gallery holds {self.index.d}", field="descriptors"
            )
        allowed = None
        if center is not None and radius_m is not None:
            allowed = self.cells.within(center[0], center[1], radius_m)
        distances, positions = search(self.index, queries, k, precision, allowed)
        return [
            [(float(d), int(p)) for d, p in zip(row_d, row_p) if p >= 0] for row_d, row_p in zip(distances, positions)
        ]


class GalleryStore:
    """All cities' galleries under one root. One writer per city at a time; any number of readers."""

    def __init__(self, root: str | Path, keep: int = DEFAULT_KEEP):
        self.root = Path(root)
        self.keep = keep

    def city_dir(self, city: str) -> Path:
        return self.root / check_city(city)

    def cities(self) -> list[str]:
        if not self.root.is_dir():
            return []
        return sorted(p.name for p in self.root.iterdir() if (p / "CURRENT").exists())

    def versions(self, city: str) -> list[str]:
        folder = self.city_dir(city) / "versions"
        return sorted(p.name for p in folder.iterdir() if VERSION_NAME.match(p.name)) if folder.is_dir() else []

    def current_version(self, city: str) -> str | None:
        pointer = self.city_dir(city) / "CURRENT"
        return pointer.read_text().strip() if pointer.exists() else None

    def _version_folder(self, city: str, version: str | None) -> Path:
        asked = version
        version = version or self.current_version(city)
        if version is None:
            known = ", ".join(self.cities()) or "none"
            raise NotFoundError(f"no gallery for city {city!r}; cities: {known}", field="city")
        if not VERSION_NAME.fullmatch(version):
            # A name from a client (the shard's Reload) must never walk out of the city's versions folder.
            if asked:
                raise InputError(f"{version!r} is not a version name (v and 6 digits, e.g. v000001)", field="version")
            raise CorruptFileError(f"names {version!r}, not a version", source=str(self.city_dir(city) / "CURRENT"))
        folder = self.city_dir(city) / "versions" / version
        if not folder.is_dir():
            raise NotFoundError(
                f"city {city!r} has no version {version!r}; versions: {', '.join(self.versions(city))}", field="version"
            )
        return folder

    def open(self, city: str, version: str | None = None) -> GalleryVersion:
        return GalleryVersion(self._version_folder(city, version))

    def manifest(self, city: str, version: str | None = None) -> dict:
        """The (current) version's checked manifest, without loading its items or index."""
        return read_manifest(self._version_folder(city, version))

    def build(
        self,
        city: str,
        records: list[ImageRecord],
        embedder,
        *,
        index_type: str = "flat",
        pois: PoiTable | None = None,
        add_to_current: bool = False,
        progress=None,
    ) -> BuildReport:
        """Publish a version holding `records` (plus the current items when `add_to_current`).

        Only items not in the current version with the same model id go through `embedder`;
        a new model id means a full re-embed, never a mix.
        """
        started = time.monotonic()
        check_city(city)
        previous = self.open(city) if self.current_version(city) else None
        items = {item["key"]: item for item in previous.items} if previous and add_to_current else {}
        for record in records:
            items[record.item_key] = item_from_record(record, city)
        if not items:
            raise InputError("a gallery needs at least one item", field="records")
        keys = list(items)
        reusable: dict[str, np.ndarray] = {}
        if previous and previous.model_id == embedder.model_id:
            old = previous.descriptors()
            reusable = {item["key"]: old[i] for i, item in enumerate(previous.items)}
        elif previous:
            log.info("model changed from %s to %s: re-embedding all of %s", previous.model_id, embedder.model_id, city)
        missing = [key for key in keys if key not in reusable]
        descriptors = np.zeros((len(keys), embedder.descriptor_dim), np.float32)
        if missing:
            fresh = embedder.embed_files([items[key]["path"] for key in missing], progress=progress)
            fresh_by_key = dict(zip(missing, fresh))
        for i, key in enumerate(keys):
            descriptors[i] = reusable[key] if key in reusable else fresh_by_key[key]
        if pois is None and previous is not None:
            pois = previous.pois
        version = self.publish(
            city,
            [items[k] for k in keys],
            descriptors,
            embedder.model_id,
            index_type,
            pois,
            previous.version if previous else None,
        )
        removed = len({item["key"] for item in previous.items} - set(keys)) if previous else 0
        return BuildReport(
            city, version, len(keys), len(missing), len(keys) - len(missing), removed, time.monotonic() - started
        )

    def remove(self, city: str, keys_or_pano_ids: list[str]) -> BuildReport:
        """Publish a version without the named items (item keys or whole panoramas); nothing is re-embedded."""
        started = time.monotonic()
        previous = self.open(city)
        doomed = set(keys_or_pano_ids)
        keep = [
            i for i, item in enumerate(previous.items) if item["key"] not in doomed and item["pano_id"] not in doomed
        ]
        if len(keep) == len(previous.items):
            raise NotFoundError(f"none of {sorted(doomed)[:5]} is in {city} {previous.version}", field="items")
        if not keep:
            raise InputError("removing every item would leave an empty gallery", field="items")
        descriptors = previous.descriptors()[keep]
        version = self.publish(
            city,
            [previous.items[i] for i in keep],
            descriptors,
            previous.model_id,
            previous.manifest.get("index_type", "flat"),
            previous.pois,
            previous.version,
        )
        return BuildReport(
            city, version, len(keep), 0, len(keep), len(previous.items) - len(keep), time.monotonic() - started
        )

    def rollback(self, city: str, version: str) -> None:
        """Publish an earlier version again; it must still exist (not garbage-collected)."""
        self.open(city, version)  # validates it fully before anyone is pointed at it
        self._point_current(city, version)

    def gc(self, city: str, keep: int | None = None) -> list[str]:
        """Delete all but the newest `keep` versions (never the published one) and abandoned builds."""
        keep = self.keep if keep is None else keep
        folder = self.city_dir(city) / "versions"
        current = self.current_version(city)
        for stale in folder.glob(".build-*"):
            shutil.rmtree(stale, ignore_errors=True)
        versions = self.versions(city)
        doomed = [v for v in versions[: max(0, len(versions) - keep)] if v != current]
        for version in doomed:
            shutil.rmtree(folder / version)
        return doomed

    def publish(
        self,
        city: str,
        items: list[dict],
        descriptors: np.ndarray,
        model_id: str,
        index_type: str,
        pois: PoiTable | None = None,
        parent: str | None = None,
    ) -> str:
        """Write `items` (dicts with the item fields) and their descriptors as a new version, publish it.

        `build` and `remove` end here; it is public for callers that computed descriptors
        elsewhere (tests, tools). Returns the new version's name.
        """
        if len(items) != len(descriptors) or not items:
            raise InputError(f"{len(items)} items for {len(descriptors)} descriptors", field="descriptors")
        folder = self.city_dir(city) / "versions"
        folder.mkdir(parents=True, exist_ok=True)
        existing = self.versions(city)
        version = f"v{(int(existing[-1][1:]) if existing else 0) + 1:06d}"
        staging = folder / f".build-{version}-{os.getpid()}"
        shutil.rmtree(staging, ignore_errors=True)
        staging.mkdir()
        _fsync_write(staging / "items.jsonl", "".join(json.dumps(item) + "\n" for item in items).encode())
        with open(staging / "descriptors.npy", "wb") as handle:
            np.save(handle, descriptors)
            handle.flush()
            os.fsync(handle.fileno())
        _fsync_write(staging / "index.faiss", faiss.serialize_index(build_index(descriptors, index_type)).tobytes())
        if pois is not None and len(pois):
            write_pois(pois, staging / "pois.csv")
        lat = [item["lat"] for item in items]
        lng = [item["lng"] for item in items]
        manifest = {
            "city": city,
            "version": version,
            "parent_version": parent,
            "model_id": model_id,
            "descriptor_dim": int(descriptors.shape[1]),
            "metric": "l2",
            "index_type": index_type,
            "count": len(items),
            "created_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "bbox": {"min_lat": min(lat), "min_lng": min(lng), "max_lat": max(lat), "max_lng": max(lng)},
            "files": {name: _sha256(staging / name) for name in ("items.jsonl", "descriptors.npy", "index.faiss")},
        }
        if (staging / "pois.csv").exists():
            manifest["files"]["pois.csv"] = _sha256(staging / "pois.csv")
        _fsync_write(staging / "manifest.json", json.dumps(manifest, indent=2).encode())
        os.replace(staging, folder / version)
        self._point_current(city, version)
        self.gc(city)
        log.info("published %s %s: %d items, model %s", city, version, len(items), model_id)
        return version

    def _point_current(self, city: str, version: str) -> None:
        pointer = self.city_dir(city) / "CURRENT"
        temporary = pointer.with_name(f".CURRENT-{os.getpid()}")
        _fsync_write(temporary, version.encode())
        os.replace(temporary, pointer)


def item_from_record(record: ImageRecord, city: str) -> dict:
    return {
        "key": record.item_key,
        "path": record.path,
        "lat": record.lat,
        "lng": record.lng,
        "city": city,
        "date": record.date,
        "heading": record.heading,
        "pano_id": record.pano_id,
        "crop_index": record.crop_index,
        "pano_path": record.pano_path,
    }
