"""The gallery store: one folder per city, one immutable manifest per version, published atomically.

    <root>/<city>/CURRENT                 the published version's name (replaced atomically)
    <root>/<city>/segments/               content-addressed descriptor and item files (vpr.gallery.segments)
    <root>/<city>/versions/v000003/       manifest.json[, removed.npy][, index.faiss][, pois.csv]

A version is a list of segments plus the rows of them it removed. What is shared: a new version
lists its parent's segments again and writes only its new rows, so the 3 kept versions cost one
gallery plus their changes; a segment most of whose rows a version removed is copied (its live
rows rewritten) instead, which bounds the dead rows any version keeps alive. What is not shared:
removed.npy, pois.csv and, for the approximate index types, index.faiss, which each version writes
whole (positions shift whenever rows before them go); an IVF-PQ index is a few dozen bytes per row,
IVF-Flat and HNSW copy the vectors and cost a full gallery per version. An IVF index is trained on a
sample and filled chunk by chunk; a revision instead carries its parent's over (the trained lists and
codebooks, the codes of the rows it keeps, renumbered) and codes only its new rows, until the rows
added and removed since the training pass `retrain_after` of those it was trained on (the manifest's
index_training). Exact (flat) search needs no index file: it scans the memory-mapped
segments (vpr.gallery.index.ExactSegments), so versions share the vectors in RAM too, and a hot
swap maps the new version beside the old at the cost of its new rows only. IVF indexes are read
with faiss.IO_FLAG_MMAP (inverted lists stay on disk), HNSW with IO_FLAG_MMAP_IFC. What an IVF-PQ
index holds in RAM is mostly its precomputed distance table, which faiss builds on read and cannot
share; a swap opens the new version without one and moves the table over (`move_search_table`).

Publishing writes new segments first, then the version's files into a staging folder, renames the
folder into place, and swaps CURRENT: a build killed at any point leaves the last good version
published and its segments in place; gc deletes the versions past `keep` (never the published one)
and then the segments no remaining version lists. Checks on open: the manifest, the size of every
segment and the SHA-256 of each (once per process and file, see vpr.gallery.segments), and the
SHA-256 of the version's own files every time.

Builds are incremental: items already in the published version (same model id) keep their
descriptors and, when their metadata is unchanged, their place in a shared segment; only new items
go through the model. Descriptors stream: `publish` takes chunks, a build embeds a chunk at a time.

A city may be split into partitions (vpr.gallery.partitions), each served by its own shard: one
version still covers them all, so publishing, rollback and gc stay atomic for the whole city, and
the manifest adds each partition's count and bbox; its segments say their partition, and each
partition of an approximate type has its own index-pNNN.faiss.

Versions written before segments (items.jsonl, descriptors.npy, index.faiss in the version folder)
still open and serve; the next build copies their rows into segments.
"""

from __future__ import annotations

import json
import logging
import os
import re
import shutil
import time
import weakref
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import faiss
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from vpr.datasets import ImageRecord
from vpr.errors import CorruptFileError, InputError, ModelMismatchError, NotFoundError, VPRError
from vpr.gallery.cells import GeoCells
from vpr.gallery.index import (
    APPROXIMATE_FROM,
    RETRAIN_AFTER,
    ExactSegments,
    carried_index,
    check_index_type,
    fill_index,
    index_type_for,
    search,
    search_table_bytes,
)
from vpr.gallery.items import item_from_record, item_table, null_safe_equal
from vpr.gallery.partitions import (
    PartitionedWriter,
    check_partition,
    check_partitions,
    partition_rows,
    partitions_of,
)
from vpr.gallery.segments import SegmentSet, carried_positions, default_segment_rows, sha256_file
from vpr.pixels import file_thumbnails
from vpr.poi import PoiTable, read_pois, write_pois

log = logging.getLogger(__name__)

CITY_NAME = re.compile(r"^[a-z0-9][a-z0-9_-]{0,63}$")
VERSION_NAME = re.compile(r"^v\d{6}$")
DEFAULT_KEEP = 3
FORMAT = 2  # manifests with segments; format 1 (no "format" key) kept everything in the version folder
EMBED_CHUNK = 4096  # items embedded (and written) per step of a build
COPY_CHUNK = 1 << 16  # rows per step when copying or indexing rows that already sit in segments

__all__ = ["BuildReport", "GalleryStore", "GalleryVersion", "check_city", "item_from_record", "read_manifest"]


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
    if manifest.get("format", 1) not in (1, FORMAT):
        raise CorruptFileError(
            f"store format {manifest['format']} is newer than this code reads ({FORMAT}): upgrade vpr",
            source=str(path),
        )
    return manifest


def index_file(partition: int | None) -> str:
    """A version's approximate index file: one per partition when the city is split."""
    return "index.faiss" if partition is None else f"index-p{partition:03d}.faiss"


def partition_view(manifest: dict, partition: int | None) -> dict:
    """What a reader of one partition sees of a version without opening it: count and bbox."""
    if partition is None or partitions_of(manifest) == 1:
        return {"count": manifest["count"], "bbox": manifest["bbox"]}
    return manifest["partitions"][check_partition(partition, partitions_of(manifest), manifest["city"])]


class GalleryVersion:
    """A published, immutable version of one city's gallery, opened for search.

    `items` is a vpr.gallery.items.ItemTable (vectorised columns; `items.item(position)` for one hit).
    `partition`: of a city split into partitions (vpr.gallery.partitions), open that partition's rows
    only, with its own index; positions then number that partition's rows. Opened whole, a split city's
    items are all there, but with an approximate index type it searches only partition by partition.
    """

    def __init__(
        self, folder: Path, partition: int | None = None, *, items_only: bool = False, search_table: bool = True
    ):
        self.folder = folder
        self.manifest = read_manifest(folder)
        self.city: str = self.manifest["city"]
        self.version: str = self.manifest["version"]
        self.model_id: str = self.manifest["model_id"]
        self.dim = int(self.manifest["descriptor_dim"])
        self.index_type: str = self.manifest.get("index_type", "flat")
        self.partitions = partitions_of(self.manifest)
        if partition is not None:
            check_partition(partition, self.partitions, self.city)
        self.partition = partition if self.partitions > 1 else None
        self.segments = self._open_segments(items_only) if "segments" in self.manifest else self._open_old_format()
        self.items = self.segments.items
        expected = partition_view(self.manifest, self.partition)["count"]
        if len(self.items) != expected:
            raise CorruptFileError(
                f"{len(self.items)} items, manifest says {expected}", source=str(folder / "manifest.json")
            )
        self.lat, self.lng = self.items.lat, self.items.lng
        self.cells = GeoCells(self.lat, self.lng)
        self.items_only = items_only
        self.index = None if items_only else self._read_index(search_table)
        pois = folder / "pois.csv"
        self.pois = (
            read_pois(self._checked("pois.csv")) if pois.exists() else PoiTable([], [], np.zeros(0), np.zeros(0))
        )

    def _checked(self, name: str) -> Path:
        path = self.folder / name
        if name not in self.manifest["files"]:
            raise CorruptFileError("file is not listed in the manifest", source=str(path))
        if not path.exists():
            raise CorruptFileError("file is missing from the gallery version", source=str(path))
        if sha256_file(path) != self.manifest["files"][name]:
            raise CorruptFileError("checksum does not match the manifest (corrupt or truncated)", source=str(path))
        return path

    def _open_segments(self, items_only: bool = False) -> SegmentSet:
        removed = np.zeros(0, np.int64)
        if "removed.npy" in self.manifest["files"]:
            path = self._checked("removed.npy")
            try:
                removed = np.load(path).astype(np.int64)
            except ValueError as error:
                raise CorruptFileError(f"cannot read the removed rows ({error})", source=str(path)) from None
        entries = self.manifest["segments"]
        if self.partition is not None:
            entries, removed = partition_rows(entries, removed, self.partition)
        try:
            segments = self.folder.parent.parent / "segments"
            return SegmentSet.open(segments, entries, removed, self.dim, hash_descriptors=not items_only)
        except CorruptFileError as error:
            if error.source is None:
                raise CorruptFileError(error.message, source=str(self.folder / "manifest.json")) from None
            raise

    def _open_old_format(self) -> SegmentSet:
        """A version written before segments: items.jsonl and descriptors.npy in its folder."""
        path = self._checked("items.jsonl")
        lines = path.read_text().splitlines()
        table = item_table([json.loads(line) for line in lines if line])
        path = self._checked("descriptors.npy")
        try:
            descriptors = np.load(path, mmap_mode="r")
        except ValueError as error:
            raise CorruptFileError(f"cannot read descriptors ({error})", source=str(path)) from None
        if descriptors.shape != (len(table), self.dim):
            raise CorruptFileError(f"descriptors of shape {descriptors.shape} for {len(table)} items", source=str(path))
        return SegmentSet([descriptors], [table], [None], np.zeros(0, np.int64))

    def _read_index(self, search_table: bool = True, checked: bool = True):
        if self.index_type == "flat":
            return ExactSegments(self.segments.blocks, self.segments.offsets, self.segments.rows)
        if self.partitions > 1 and self.partition is None:
            return None  # each partition has its own index; whole, the city is read for its items
        name = index_file(self.partition)
        path = self._checked(name) if checked else self.folder / name
        # Approximate indexes stay on disk where faiss allows it: a swap maps the new one beside the old.
        flags = 0 if "segments" not in self.manifest else faiss.IO_FLAG_MMAP
        if self.index_type == "hnsw" and flags:
            flags = faiss.IO_FLAG_MMAP_IFC
        if not search_table:
            flags |= faiss.IO_FLAG_SKIP_PRECOMPUTE_TABLE
        try:
            index = faiss.read_index(str(path), flags)
        except RuntimeError as error:
            raise CorruptFileError(
                f"faiss cannot read the index ({str(error).splitlines()[0]})", source=str(path)
            ) from None
        if index.ntotal != len(self.items) or index.d != self.dim:
            raise CorruptFileError(
                f"index holds {index.ntotal}×{index.d}, manifest says {len(self.items)}×{self.dim}", source=str(path)
            )
        return index

    def set_search_table(self, wanted: bool) -> weakref.ref | None:
        """Re-read the index with (or without) IVF-PQ's precomputed distance table; without it a search
        computes its tables list by list, which is slower. Searches in flight keep the index they began
        with: the weak reference returned says when they have let it go. None when nothing changed."""
        held = search_table_bytes(self.index)
        if held is None or (held > 0) == wanted:
            return None
        replaced = weakref.ref(self.index)
        self.index = self._read_index(wanted, checked=False)  # checked on open; a version never changes
        return replaced

    def descriptors(self, positions) -> np.ndarray:
        """Stored descriptors of these positions (len, D); a rebuild reuses them."""
        return self.segments.descriptors(np.asarray(positions, np.int64))

    @property
    def memory_bytes(self) -> int:
        """Bytes that search maps: the descriptor segments (flat) or the index file (file-backed pages)."""
        if isinstance(self.index, ExactSegments):
            return int(sum(block.nbytes for block in self.segments.blocks))
        if self.index is None:
            return 0
        return (self.folder / index_file(self.partition)).stat().st_size

    def bounding_box(self) -> dict:
        return partition_view(self.manifest, self.partition)["bbox"]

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
        if self.items_only:
            raise InputError(f"{self.city} {self.version} was opened for its items only", field="items_only")
        if self.index is None:
            raise InputError(
                f"{self.city} is split into {self.partitions} partitions, each with its own {self.index_type} index: "
                "search it partition by partition",
                field="partition",
            )
        queries = np.atleast_2d(np.asarray(queries, np.float32))
        if queries.shape[1] != self.index.d:
            raise InputError(
                f"descriptor dim {queries.shape[1]}, the gallery holds {self.index.d}", field="descriptors"
            )
        allowed = None
        if center is not None and radius_m is not None:
            allowed = self.cells.within(center[0], center[1], radius_m)
        distances, positions = search(self.index, queries, k, precision, allowed, self.descriptors)
        return [
            [(float(d), int(p)) for d, p in zip(row_d, row_p) if p >= 0] for row_d, row_p in zip(distances, positions)
        ]


def move_search_table(old: GalleryVersion, new: GalleryVersion, wait_s: float = 30.0) -> None:
    """A swap's last step, once searches go to `new` (opened with search_table=False): drop `old`'s
    table, wait up to `wait_s` until the searches in flight on it have let it go, then build `new`'s,
    so that RAM holds one table at a time. `old` serves on without one (a split city's previous version
    stays while routers move on). Blocking."""
    try:
        released = old.set_search_table(False)
    except CorruptFileError as error:  # gc removed the old version's folder: it keeps its table
        log.warning("%s %s: cannot drop its search table: %s", old.city, old.version, error)
        released = None
    deadline = time.monotonic() + wait_s
    while released is not None and released() is not None and time.monotonic() < deadline:
        time.sleep(0.01)
    if released is not None and released() is not None:
        log.warning(
            "%s %s: its search table is still held after %.0f s; building %s's beside it",
            old.city,
            old.version,
            wait_s,
            new.version,
        )
    new.set_search_table(True)


def _bbox(items) -> dict:
    return {
        "min_lat": float(items.lat.min()),
        "min_lng": float(items.lng.min()),
        "max_lat": float(items.lat.max()),
        "max_lng": float(items.lng.max()),
    }


def _write_index(path: Path, index_type: str, rows: SegmentSet, carried: tuple[Path, np.ndarray] | None) -> None:
    """An approximate index over `rows`: the `carried` (parent index file, each parent row's new position)
    renumbered with the new rows added, or one trained on a seeded sample and filled chunk by chunk."""
    count, rng = len(rows.items), np.random.default_rng(0)
    if carried is not None:
        parent, new_ids = carried
        index = faiss.read_index(str(parent), faiss.IO_FLAG_SKIP_PRECOMPUTE_TABLE)  # coding needs no search table
        if index.ntotal != len(new_ids):
            raise CorruptFileError(f"index holds {index.ntotal} rows, its version {len(new_ids)}", source=str(parent))
        index = carried_index(index, new_ids, count, rows.descriptors)
    else:
        index = fill_index(
            index_type,
            count,
            rows.dim,
            lambda n: rows.descriptors(np.sort(rng.choice(count, n, replace=False))),
            rows.live_chunks(COPY_CHUNK),
        )
    faiss.write_index(index, str(path))
    with open(path, "rb") as handle:
        os.fsync(handle.fileno())


def with_thumbs(items: pa.Table, thumbs: list[bytes | None]) -> pa.Table:
    """The item rows with their thumbnails (vpr.pixels; None for an image that is not tiny)."""
    at = items.schema.get_field_index("thumb")
    return items.set_column(at, items.schema.field("thumb"), pa.array(thumbs, pa.binary()))


def _chunks(items, descriptors) -> Iterator[tuple[object, np.ndarray]]:
    """(items, descriptors) pairs from one chunk each or two iterables of chunks of equal lengths."""
    if isinstance(descriptors, np.ndarray):
        yield items, descriptors
        return
    ended = object()
    item_chunks, descriptor_chunks = iter(items), iter(descriptors)
    while True:
        chunk_items, chunk = next(item_chunks, ended), next(descriptor_chunks, ended)
        if chunk_items is ended and chunk is ended:
            return
        if chunk_items is ended or chunk is ended:
            raise InputError("items and descriptors come in different numbers of chunks", field="descriptors")
        yield chunk_items, chunk


class GalleryStore:
    """All cities' galleries under one root. One writer per city at a time (a build, remove, rollback
    or gc); any number of readers. `segment_rows` overrides the rows per segment (tests use small ones)."""

    def __init__(
        self,
        root: str | Path,
        keep: int = DEFAULT_KEEP,
        segment_rows: int | None = None,
        approximate_from: int = APPROXIMATE_FROM,
        retrain_after: float = RETRAIN_AFTER,
    ):
        """`approximate_from`: the size from which a build whose index type is "auto" uses IVF-PQ.
        `retrain_after`: the share of an IVF index's training rows that a version's additions and removals
        since that training may reach before its index is trained afresh (0: every version retrains)."""
        self.root = Path(root)
        self.keep = keep
        self.segment_rows = segment_rows
        self.approximate_from = approximate_from
        self.retrain_after = retrain_after

    def city_dir(self, city: str) -> Path:
        return self.root / check_city(city)

    def segments_dir(self, city: str) -> Path:
        return self.city_dir(city) / "segments"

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

    def open(
        self,
        city: str,
        version: str | None = None,
        partition: int | None = None,
        *,
        items_only: bool = False,
        search_table: bool = True,
    ) -> GalleryVersion:
        """The (current) version, checked. `items_only`: for a reader of its items, POIs and manifest (the
        gateway's catalog), which skips hashing the descriptors and reading the index; it cannot search.
        `search_table=False`: for a swap, see `move_search_table`."""
        return GalleryVersion(
            self._version_folder(city, version), partition, items_only=items_only, search_table=search_table
        )

    def manifest(self, city: str, version: str | None = None) -> dict:
        """The (current) version's checked manifest, without loading its items or index."""
        return read_manifest(self._version_folder(city, version))

    def build(
        self,
        city: str,
        records: list[ImageRecord],
        embedder,
        *,
        index_type: str = "auto",
        pois: PoiTable | None = None,
        add_to_current: bool = False,
        retire: Sequence[str] = (),
        partitions: int | None = None,
        rebuild: bool = False,
        progress=None,
    ) -> BuildReport:
        """Publish a version holding `records` (plus the current items when `add_to_current`), without the
        current version's panoramas whose ids are in `retire`, split into `partitions` (default: as the
        current version is, else 1; a new count moves every row, vpr.gallery.partitions).

        Only items not in the current version with the same model id go through `embedder`, unless
        `rebuild`, which embeds every item again. Descriptors of two models are never mixed: a build of
        `records` alone under a new model id embeds them all, and an update (`add_to_current`) under a new
        one is refused, naming both ids, unless `rebuild`. A record of a retired panorama is a new capture
        under the old id: it is embedded afresh, never given the old capture's descriptor.
        """
        started = time.monotonic()
        check_city(city)
        check_index_type(index_type)
        previous = self.open(city) if self.current_version(city) else None
        wanted = item_table(list({record.item_key: item_from_record(record, city) for record in records}.values()))
        absent = np.zeros(0, np.int64)  # positions of the previous version that this build drops
        if previous is not None and not add_to_current:
            absent = np.setdiff1d(np.arange(len(previous.items)), previous.items.positions_where("key", wanted["key"]))
        retired = absent[:0]
        if previous is not None and retire:
            retired = previous.items.positions_where("pano_id", list(retire))
        absent = np.union1d(absent, retired)
        if previous is not None and previous.model_id != embedder.model_id and add_to_current and not rebuild:
            raise ModelMismatchError(
                f"{city} {previous.version} was built with model {previous.model_id}, the embedder is "
                f"{embedder.model_id}: an update would mix their descriptors. Rebuild it to embed every item "
                "with the new model (vpr gallery update --rebuild)",
                field="model_id",
            )
        same_model = previous is not None and previous.model_id == embedder.model_id
        base = previous if same_model and not rebuild else None
        if previous is not None and base is None:
            why = "rebuilding" if same_model else f"model changed from {previous.model_id} to {embedder.model_id}"
            log.info("%s: re-embedding all of %s", why, city)
            if add_to_current:
                kept = np.setdiff1d(
                    np.arange(len(previous.items)),
                    np.union1d(previous.items.positions_where("key", wanted["key"]), retired),
                )
                old = pa.Table.from_pylist(previous.items.items_at(kept), schema=wanted.schema) if len(kept) else None
                wanted = pa.concat_tables([old, wanted]) if old is not None else wanted
        if len(wanted) == 0 and (base is None or len(absent) == len(previous.items)):
            raise InputError("a gallery needs at least one item", field="records")
        at = np.full(len(wanted), -1, np.int64)  # each wanted item's position in `base`, -1 when new
        if base is not None:
            keys = base.items.column("key").combine_chunks()
            at = pc.fill_null(pc.index_in(wanted["key"], value_set=keys), -1).to_numpy().astype(np.int64)
            at[np.isin(at, retired)] = -1  # a retired panorama's new capture is new, whatever its key
        known = at >= 0
        same = np.zeros(len(wanted), bool)
        if known.any():
            rows = base.segments.rows.physical(at[known])
            same[known] = null_safe_equal(wanted.filter(pa.array(known)), base.items.table.take(pa.array(rows)))
        changed = known & ~same  # metadata changed: a new row, with the stored descriptor
        missing = wanted.filter(pa.array(~known))

        def fresh() -> Iterator[tuple[pa.Table, np.ndarray]]:
            if changed.any():
                # New metadata, same image: the stored descriptor and thumbnail carry over.
                rows = wanted.filter(pa.array(changed))
                yield with_thumbs(rows, base.items.thumbnails(at[changed])), base.descriptors(at[changed])
            for start in range(0, len(missing), EMBED_CHUNK):
                chunk = missing.slice(start, EMBED_CHUNK)
                paths = chunk["path"].to_pylist()
                # The embedder first: it reads every file under the product's image rules and names a bad one.
                descriptors = embedder.embed_files(paths, progress=progress)
                yield with_thumbs(chunk, file_thumbnails(paths)), descriptors

        if pois is None and previous is not None:
            pois = previous.pois
        version = self._publish(
            city,
            model_id=embedder.model_id,
            dim=embedder.descriptor_dim,
            index_type=index_type,
            pois=pois,
            parent=previous.version if previous else None,
            base=base,
            drop=np.concatenate([absent, at[changed]]) if base is not None else np.zeros(0, np.int64),
            fresh=fresh(),
            partitions=partitions,
        )
        count = self.manifest(city, version)["count"]
        return BuildReport(
            city, version, count, len(missing), count - len(missing), len(absent), time.monotonic() - started
        )

    def remove(self, city: str, keys_or_pano_ids: list[str]) -> BuildReport:
        """Publish a version without the named items (item keys or whole panoramas); nothing is re-embedded."""
        started = time.monotonic()
        previous = self.open(city)
        doomed = sorted(set(keys_or_pano_ids))
        drop = np.union1d(
            previous.items.positions_where("key", doomed), previous.items.positions_where("pano_id", doomed)
        )
        if not len(drop):
            raise NotFoundError(f"none of {doomed[:5]} is in {city} {previous.version}", field="items")
        if len(drop) == len(previous.items):
            raise InputError("removing every item would leave an empty gallery", field="items")
        version = self._revise(previous, drop=drop, fresh=())
        count = len(previous.items) - len(drop)
        return BuildReport(city, version, count, 0, count, len(drop), time.monotonic() - started)

    def revise(
        self,
        city: str,
        items=(),
        descriptors=(),
        *,
        remove: Iterable[str] = (),
        index_type: str | None = None,
        partitions: int | None = None,
    ) -> str:
        """Publish the current version changed: without the `remove`d items (keys or panorama ids), with
        `items` and their `descriptors` added (one chunk each, or iterables of chunks as in `publish`),
        replacing any item of the same key, split into `partitions` (default: as it is). Unchanged segments
        are shared; nothing is re-embedded. `revise(city, partitions=N)` alone re-splits the city."""
        previous = self.open(city)
        doomed = sorted(set(remove))
        drop = np.union1d(
            previous.items.positions_where("key", doomed), previous.items.positions_where("pano_id", doomed)
        )
        return self._revise(
            previous, drop=drop, fresh=_chunks(items, descriptors), index_type=index_type, partitions=partitions
        )

    def _revise(
        self, previous: GalleryVersion, *, drop, fresh, index_type: str | None = None, partitions: int | None = None
    ) -> str:
        return self._publish(
            previous.city,
            model_id=previous.model_id,
            dim=previous.dim,
            index_type=index_type or previous.manifest.get("index_choice", previous.index_type),
            pois=previous.pois,
            parent=previous.version,
            base=previous,
            drop=drop,
            fresh=fresh,
            replace_keys=True,
            partitions=partitions,
        )

    def rollback(self, city: str, version: str) -> None:
        """Publish an earlier version again; it must still exist (not garbage-collected)."""
        self.open(city, version)  # validates it fully before anyone is pointed at it
        self._point_current(city, version)

    def gc(self, city: str, keep: int | None = None) -> list[str]:
        """Delete all but the newest `keep` versions (never the published one), abandoned builds, and
        the segments no remaining version lists. Returns the versions deleted."""
        keep = self.keep if keep is None else keep
        folder = self.city_dir(city) / "versions"
        current = self.current_version(city)
        for stale in folder.glob(".build-*"):
            shutil.rmtree(stale, ignore_errors=True)
        versions = self.versions(city)
        doomed = [v for v in versions[: max(0, len(versions) - keep)] if v != current]
        for version in doomed:
            (folder / version / "manifest.json").unlink()  # first: a half-deleted folder lists nothing
            shutil.rmtree(folder / version)
        self._collect_segments(city)
        return doomed

    def _collect_segments(self, city: str) -> None:
        """Delete segment files that no version lists (a killed build's leftovers, collected versions')."""
        segments = self.segments_dir(city)
        if not segments.is_dir():
            return
        listed: set[str] = set()
        for version in self.versions(city):
            try:
                manifest = read_manifest(self.city_dir(city) / "versions" / version)
            except NotFoundError:
                continue  # a folder whose deletion was interrupted: it lists nothing any more
            except VPRError as error:
                log.warning("%s: not collecting segments, %s is unreadable: %s", city, version, error)
                return
            for entry in manifest.get("segments", ()):
                listed.update((entry["descriptors"]["file"], entry["items"]["file"]))
        freed = [path for path in segments.iterdir() if path.name not in listed]
        for path in freed:
            path.unlink(missing_ok=True)
        if freed:
            log.info("%s: deleted %d segment files no version lists", city, len(freed))

    def publish(
        self,
        city: str,
        items,
        descriptors,
        model_id: str,
        index_type: str,
        pois: PoiTable | None = None,
        parent: str | None = None,
        partitions: int = 1,
    ) -> str:
        """Write items and their descriptors as a new version, split into `partitions`, publish it; returns
        its name.

        `items` (item dicts or a table of the item columns, vpr.gallery.items) and `descriptors`
        ((N, D) float32) are one chunk each, or two iterables yielding chunks of matching lengths:
        a caller can publish 10^7 rows without holding them, since each chunk is written to segment
        files before the next is asked for. For callers that computed descriptors elsewhere (tests,
        tools, bulk imports); `build`, `remove` and `revise` share the previous version's segments.
        """
        chunks = _chunks(items, descriptors)
        first = next(chunks, None)
        if first is None or len(first[1]) == 0:
            raise InputError("a gallery needs at least one item", field="descriptors")
        dim = int(np.shape(first[1])[1]) if np.ndim(first[1]) == 2 else 0
        if not dim:
            raise InputError(f"descriptors of shape {np.shape(first[1])}, need (N, D)", field="descriptors")

        def all_chunks():
            yield first
            yield from chunks

        return self._publish(
            city,
            model_id=model_id,
            dim=dim,
            index_type=index_type,
            pois=pois,
            parent=parent,
            base=None,
            drop=np.zeros(0, np.int64),
            fresh=all_chunks(),
            partitions=partitions,
        )

    def _publish(
        self,
        city: str,
        *,
        model_id: str,
        dim: int,
        index_type: str,
        pois: PoiTable | None,
        parent: str | None,
        base: GalleryVersion | None,
        drop: np.ndarray,
        fresh: Iterable,
        replace_keys: bool = False,
        partitions: int | None = None,
    ) -> str:
        """The one way a version is written: `base`'s rows minus the `drop`ped positions (its segments
        listed again, or copied when mostly dropped or split otherwise), then the `fresh` (items,
        descriptors) chunks, each row into its partition's segments."""
        check_index_type(index_type)
        if partitions is None:
            partitions = partitions_of(base.manifest) if base is not None else 1
        check_partitions(partitions)
        folder = self.city_dir(city) / "versions"
        folder.mkdir(parents=True, exist_ok=True)
        existing = self.versions(city)
        version = f"v{(int(existing[-1][1:]) if existing else 0) + 1:06d}"
        staging = folder / f".build-{version}-{os.getpid()}"
        shutil.rmtree(staging, ignore_errors=True)
        staging.mkdir()
        writer = PartitionedWriter(
            self.segments_dir(city), dim, self.segment_rows or default_segment_rows(dim), partitions
        )
        try:
            dropped, added = [np.asarray(drop, np.int64)], 0
            for chunk_items, chunk in fresh:
                table = item_table(chunk_items)
                if base is not None and replace_keys:
                    dropped.append(base.items.positions_where("key", table["key"]))
                writer.add(table, chunk)
                added += len(table)
            dropped = np.unique(np.concatenate(dropped))
            entries, removed = [], []
            if base is not None:
                entries, removed = self._keep_from(base, dropped, writer)
            entries += writer.close()
            removed = np.concatenate(removed) if removed else np.zeros(0, np.int64)
            rows = SegmentSet.open(self.segments_dir(city), entries, removed, dim)
            choice, index_type = index_type, index_type_for(index_type, len(rows.items), self.approximate_from)
            parts = self._partition_sets(city, entries, removed, dim, partitions)
            carried, training = self._carried_indexes(base, parts or [rows], index_type, len(dropped) + added)
            manifest = self._write_version_files(staging, rows, parts, index_type, pois, carried)
        except BaseException:
            writer.abort()
            shutil.rmtree(staging, ignore_errors=True)
            raise
        manifest = {
            "format": FORMAT,
            "city": city,
            "version": version,
            "parent_version": parent,
            "model_id": model_id,
            "descriptor_dim": dim,
            "metric": "l2",
            "index_type": index_type,
            "index_choice": choice,  # what the builder asked for: "auto" follows the size at each revision
            "count": len(rows.items),
            **({"index_training": training} if training else {}),
            "created_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "bbox": _bbox(rows.items),
            "segments": entries,
            "files": manifest,
        }
        if partitions > 1:
            manifest["partitions"] = [{"count": len(part.items), "bbox": _bbox(part.items)} for part in parts]
        _fsync_write(staging / "manifest.json", json.dumps(manifest, indent=2).encode())
        os.replace(staging, folder / version)
        self._point_current(city, version)
        self.gc(city)
        log.info(
            "published %s %s: %d items in %d segments (%d rows removed), model %s",
            city,
            version,
            len(rows.items),
            len(entries),
            len(removed),
            model_id,
        )
        return version

    def _partition_sets(self, city: str, entries: list, removed: np.ndarray, dim: int, partitions: int) -> list:
        """Each partition's rows of a version being written (none when the city is not split)."""
        if partitions == 1:
            return []
        parts = []
        for partition in range(partitions):
            chosen, dead = partition_rows(entries, removed, partition)
            if not chosen or len(dead) == sum(int(entry["rows"]) for entry in chosen):
                raise InputError(
                    f"partition {partition} of {partitions} would hold no item: split {city} into fewer partitions",
                    field="partitions",
                )
            parts.append(SegmentSet.open(self.segments_dir(city), chosen, dead, dim))
        return parts

    @staticmethod
    def _keep_from(base: GalleryVersion, dropped: np.ndarray, writer: PartitionedWriter) -> tuple[list, list]:
        """`base`'s segments for the new version, minus `dropped` positions: the segment entries listed
        again and their removed rows (numbered in the new version), after copying into `writer` the live
        rows of segments that cannot be shared (old format, or split into another number of partitions)
        or would be mostly dead."""
        segments = base.segments
        resplit = partitions_of(base.manifest) != writer.partitions
        gone = np.union1d(segments.rows.removed, segments.rows.physical(dropped))
        entries, removed, first_row = [], [], 0
        for block, entry in enumerate(segments.entries):
            start, end = int(segments.offsets[block]), int(segments.offsets[block + 1])
            dead = gone[(gone >= start) & (gone < end)] - start
            live = (end - start) - len(dead)
            if live == 0:
                continue
            if entry is None or resplit or 2 * live < end - start:
                for table, descriptors in segments.block_chunks(block, dead, COPY_CHUNK):
                    writer.add(table, descriptors)
                continue
            entries.append(entry)
            removed.append(dead + first_row)
            first_row += end - start
        return entries, removed

    def _carried_indexes(
        self, base: GalleryVersion | None, sets: list[SegmentSet], index_type: str, changed: int
    ) -> tuple[list | None, dict | None]:
        """For an IVF index type: each partition's (parent index file, each parent row's new position) when
        the parent's index carries over, else None; and the training record of the version's index (the rows
        it was trained on, the rows added and removed since). `changed`: the rows this version removed or
        added (rows of `base` copied into new segments are neither: they are coded with the same training)."""
        if index_type not in ("ivf-pq", "ivf-flat"):
            return None, None
        fresh = {"rows": sum(len(rows.items) for rows in sets), "changed": 0}
        partitions = len(sets)
        if (
            base is None
            or base.index_type != index_type
            or base.partitions != partitions
            or None in base.segments.entries
        ):
            return None, fresh
        # versions before this record was kept trained their index on themselves
        trained = base.manifest.get("index_training", {"rows": len(base.items), "changed": 0})
        changed += trained["changed"]
        if changed > self.retrain_after * trained["rows"]:
            log.info(
                "%s: %d rows changed since its index was trained on %d: training afresh",
                base.city,
                changed,
                trained["rows"],
            )
            return None, fresh
        log.info(
            "%s: carrying %s's %s index over (%d rows changed since it was trained on %d)",
            base.city,
            base.version,
            index_type,
            changed,
            trained["rows"],
        )
        carried = []
        for partition, rows in enumerate(sets):
            old = (base.segments.entries, base.segments.rows.removed)
            if partitions > 1:
                old = partition_rows(*old, partition)
            parent = base._checked(index_file(partition if partitions > 1 else None))
            carried.append((parent, carried_positions(*old, rows.entries, rows.rows.removed)))
        return carried, {"rows": trained["rows"], "changed": changed}

    @staticmethod
    def _write_version_files(
        staging: Path,
        rows: SegmentSet,
        parts: list[SegmentSet],
        index_type: str,
        pois: PoiTable | None,
        carried: list | None,
    ) -> dict:
        """removed.npy, the approximate types' index (index.faiss, or one per partition of a split city)
        and pois.csv into `staging`; their checksums."""
        if not len(rows.items):
            raise InputError("a gallery needs at least one item", field="items")
        if len(rows.rows.removed):
            with open(staging / "removed.npy", "wb") as handle:
                np.save(handle, rows.rows.removed)
                handle.flush()
                os.fsync(handle.fileno())
        if index_type != "flat":
            for at, part in enumerate(parts or [rows]):
                partition = at if parts else None
                _write_index(staging / index_file(partition), index_type, part, carried[at] if carried else None)
        if pois is not None and len(pois):
            write_pois(pois, staging / "pois.csv")
        return {path.name: sha256_file(path) for path in sorted(staging.iterdir())}

    def _point_current(self, city: str, version: str) -> None:
        pointer = self.city_dir(city) / "CURRENT"
        temporary = pointer.with_name(f".CURRENT-{os.getpid()}")
        _fsync_write(temporary, version.encode())
        os.replace(temporary, pointer)
