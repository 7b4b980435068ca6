"""Segments: immutable, content-addressed files of gallery rows, shared by every version that holds them.

    <city>/segments/<sha256>.f32     descriptors: raw little-endian float32, rows × descriptor_dim
    <city>/segments/<sha256>.arrow   the same rows' items: an Arrow IPC file (vpr.gallery.items)

A file is named by the SHA-256 of its bytes, so writing a segment that already exists is a no-op
and a version that keeps a segment from its parent just lists it again. A version's rows are its
segments' rows in order, minus the rows it removed (a sorted array of row numbers): removing 1 % of
a city keeps every segment and costs 8 bytes per removed row.

Checks on open: a segment's size (and, for items, its Arrow schema and row count) is checked every
time; its SHA-256 the first time this process opens that file (by path, size, mtime and inode).
Hashing every byte on every open would make a shard's hot swap read the whole city again, although
a new version shares almost all of its segments with the one being served; a file changed on disk
gets a new mtime and is hashed again. `verify_segment(..., full=True)` hashes regardless.
"""

from __future__ import annotations

import hashlib
import mmap
import os
import threading
import uuid
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pyarrow as pa

from vpr.errors import CorruptFileError, InputError
from vpr.gallery.items import ITEM_SCHEMA, SCHEMA_BEFORE_SEQ, SCHEMA_BEFORE_THUMB, ItemTable

DESCRIPTORS_SUFFIX = ".f32"
ITEMS_SUFFIX = ".arrow"
# A segment is the unit of sharing: large enough that a city is a few hundred files, small enough
# that a build's new rows do not drag many unchanged ones into a new file.
SEGMENT_BYTES = 64 << 20

_verified: set[tuple] = set()
_verified_lock = threading.Lock()


def sha256_file(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def default_segment_rows(descriptor_dim: int) -> int:
    return max(1024, SEGMENT_BYTES // (4 * descriptor_dim))


def _identity(path: Path) -> tuple:
    stat = path.stat()
    return (str(path), stat.st_size, stat.st_mtime_ns, stat.st_ino)


def verify_segment(path: Path, expected_bytes: int, *, full: bool = False, checksum: bool = True) -> None:
    """CorruptFileError naming `path` when it is missing, of the wrong size, or (`checksum`) not the bytes its
    name hashes; `full` hashes again a file this process has verified already."""
    try:
        size = path.stat().st_size
    except FileNotFoundError:
        raise CorruptFileError("segment is missing from the gallery store", source=str(path)) from None
    if size != expected_bytes:
        raise CorruptFileError(
            f"segment holds {size} bytes, the manifest says {expected_bytes} (truncated or replaced)", source=str(path)
        )
    if not checksum:
        return
    identity = _identity(path)
    with _verified_lock:
        if identity in _verified and not full:
            return
    if sha256_file(path) != path.name.split(".")[0]:
        raise CorruptFileError("segment's checksum does not match its name (corrupt)", source=str(path))
    with _verified_lock:
        _verified.add(identity)


class RowMap:
    """Positions (what the index and callers see) ↔ rows of a version's segments, given the removed rows."""

    def __init__(self, total: int, removed: np.ndarray):
        self.total = total
        self.removed = np.asarray(removed, np.int64)  # sorted, unique
        self.count = total - len(self.removed)
        # Position p is row p + (number of removed rows at or before it); this finds that count.
        self._shift = self.removed - np.arange(len(self.removed))

    def physical(self, positions: np.ndarray) -> np.ndarray:
        positions = np.asarray(positions, np.int64)
        return positions + np.searchsorted(self._shift, positions, side="right")

    def positions(self, rows: np.ndarray) -> np.ndarray:
        """Positions of rows that are not removed (the caller guarantees it)."""
        rows = np.asarray(rows, np.int64)
        return rows - np.searchsorted(self.removed, rows)

    def live(self, rows: np.ndarray) -> np.ndarray:
        """Positions of those `rows` that are not removed."""
        rows = np.asarray(rows, np.int64)
        return self.positions(rows[~np.isin(rows, self.removed)])

    def removed_between(self, start: int, end: int) -> np.ndarray:
        return self.removed[np.searchsorted(self.removed, start) : np.searchsorted(self.removed, end)]


def carried_positions(
    old_entries: list, old_removed: np.ndarray, new_entries: list, new_removed: np.ndarray
) -> np.ndarray:
    """Each old position's position among the new rows, or -1 where its row is gone: an old segment the new
    rows list again (the same files, in the same order) carries its rows over, unless the new rows remove them.
    Both are versions in segments (no old-format None entry)."""
    old_starts = np.cumsum([0] + [int(entry["rows"]) for entry in old_entries])
    new_starts = np.cumsum([0] + [int(entry["rows"]) for entry in new_entries])
    old_rows, new_rows = RowMap(int(old_starts[-1]), old_removed), RowMap(int(new_starts[-1]), new_removed)
    out = np.full(old_rows.count, -1, np.int64)
    following = 0  # old segments before this one are matched or passed over
    for at, entry in enumerate(new_entries):
        files = _files(entry)
        match = next((k for k in range(following, len(old_entries)) if _files(old_entries[k]) == files), None)
        if match is None:
            continue
        following = match + 1
        start, end = int(old_starts[match]), int(old_starts[match + 1])
        live = np.setdiff1d(np.arange(start, end), old_rows.removed_between(start, end))
        moved = live - start + int(new_starts[at])
        kept = ~np.isin(moved, new_rows.removed_between(int(new_starts[at]), int(new_starts[at + 1])))
        out[old_rows.positions(live[kept])] = new_rows.positions(moved[kept])
    return out


def _files(entry: dict) -> tuple[str, str]:
    return entry["descriptors"]["file"], entry["items"]["file"]


class SegmentSet:
    """One version's rows: descriptor blocks (memory-mapped) and item tables of its segments, minus removed rows.

    `entries` are the manifest's segment entries; None marks a block that is not a shared segment
    (an old-format version's descriptors.npy), which a new version copies instead of listing.
    """

    def __init__(
        self,
        descriptors: list[np.ndarray],
        tables: list[pa.Table],
        entries: list,
        removed: np.ndarray,
        mappings: list[mmap.mmap | None] | None = None,
    ):
        self.blocks = descriptors
        self._mappings = mappings or [None] * len(descriptors)  # each block's mmap, for read-ahead advice
        self.entries = entries
        self.offsets = np.cumsum([0] + [len(block) for block in descriptors])
        self.rows = RowMap(int(self.offsets[-1]), removed)
        self.items = ItemTable(pa.concat_tables(tables), self.rows)
        self.dim = int(descriptors[0].shape[1])

    @classmethod
    def open(
        cls, folder: Path, entries: list[dict], removed: np.ndarray, dim: int, *, hash_descriptors: bool = True
    ) -> SegmentSet:
        """`hash_descriptors=False` checks the descriptor files' sizes only, for a reader of items alone:
        hashing is the cost of reading every descriptor byte once."""
        if not entries:
            raise InputError("a gallery needs at least one item", field="items")
        blocks, tables, mappings = [], [], []
        for entry in entries:
            rows = int(entry["rows"])
            path = folder / entry["descriptors"]["file"]
            if entry["descriptors"]["bytes"] != rows * dim * 4:
                raise CorruptFileError(f"{rows}×{dim} float32 rows cannot take {entry['descriptors']['bytes']} bytes")
            verify_segment(path, entry["descriptors"]["bytes"], checksum=hash_descriptors)
            with open(path, "rb") as handle:
                mapping = mmap.mmap(handle.fileno(), 0, access=mmap.ACCESS_READ)
            mappings.append(mapping)
            blocks.append(np.frombuffer(mapping, "<f4").reshape(rows, dim))
            tables.append(read_item_segment(folder / entry["items"]["file"], entry["items"]["bytes"], rows))
        if len(removed) and (removed[0] < 0 or removed[-1] >= sum(len(b) for b in blocks)):
            raise CorruptFileError("removed rows lie outside the version's segments", field="removed")
        return cls(blocks, tables, list(entries), removed, mappings)

    def descriptors(self, positions: np.ndarray) -> np.ndarray:
        """(len(positions), dim) float32, gathered from the blocks."""
        rows = self.rows.physical(positions)
        if len(self.blocks) == 1:
            self._prefetch(0, rows)
            return np.asarray(self.blocks[0][rows])
        # one sort and one slice per block, instead of a mask over every row per block: a shard re-scores
        # its candidates through here on every search
        order = np.argsort(rows, kind="stable")
        ordered = rows[order]
        bounds = np.searchsorted(ordered, self.offsets)
        out = np.empty((len(rows), self.dim), np.float32)
        local = {
            int(block): ordered[bounds[block] : bounds[block + 1]] - self.offsets[block]
            for block in np.flatnonzero(bounds[1:] > bounds[:-1])
        }
        for block, block_rows in local.items():  # every block's reads asked for before any gather waits
            self._prefetch(block, block_rows)
        for block, block_rows in local.items():
            out[order[bounds[block] : bounds[block + 1]]] = self.blocks[block][block_rows]
        return out

    def _prefetch(self, block: int, rows: np.ndarray) -> None:
        """Ask the kernel for the pages of a block's `rows` before gathering them. Rows gathered from pages
        not in the page cache would fault in one at a time, each fault reading the kernel's whole read-around
        window, many rows wide; asked for all at once, the reads are only those pages and run side by side
        (README, bench/bench_prefetch.py)."""
        mapping = self._mappings[block]
        if mapping is None:
            return
        row_bytes = self.dim * 4
        for row in rows.tolist():
            first = row * row_bytes // mmap.PAGESIZE * mmap.PAGESIZE
            mapping.madvise(mmap.MADV_WILLNEED, first, (row + 1) * row_bytes - first)

    def block_chunks(self, block: int, removed: np.ndarray, chunk_rows: int) -> Iterator[tuple[pa.Table, np.ndarray]]:
        """(items, descriptors) of one block's rows not in `removed` (block-local rows), `chunk_rows` at a time."""
        start_row = int(self.offsets[block])
        for start in range(0, len(self.blocks[block]), chunk_rows):
            end = min(start + chunk_rows, len(self.blocks[block]))
            keep = np.setdiff1d(np.arange(start, end), removed)
            if len(keep):
                table = self.items.table.take(pa.array(keep + start_row))
                yield table, np.asarray(self.blocks[block][keep])

    def live_chunks(self, chunk_rows: int) -> Iterator[np.ndarray]:
        """Every position's descriptor in position order, a bounded chunk at a time."""
        for block in range(len(self.blocks)):
            start_row = int(self.offsets[block])
            for start in range(0, len(self.blocks[block]), chunk_rows):
                end = min(start + chunk_rows, len(self.blocks[block]))
                removed = self.rows.removed_between(start_row + start, start_row + end) - start_row
                chunk = self.blocks[block][start:end]
                yield np.asarray(chunk if not len(removed) else np.delete(chunk, removed - start, axis=0))


def read_item_segment(path: Path, expected_bytes: int, rows: int) -> pa.Table:
    verify_segment(path, expected_bytes)
    try:
        table = pa.ipc.open_file(pa.memory_map(str(path), "r")).read_all()
    except (pa.ArrowInvalid, OSError) as error:
        raise CorruptFileError(f"not a readable Arrow item segment ({error})", source=str(path)) from None
    if table.schema.equals(SCHEMA_BEFORE_SEQ):
        table = table.append_column(ITEM_SCHEMA.field("seq"), pa.nulls(len(table), pa.int64()))
    if table.schema.equals(SCHEMA_BEFORE_THUMB):
        table = table.append_column(ITEM_SCHEMA.field("thumb"), pa.nulls(len(table), pa.binary()))
    if not table.schema.equals(ITEM_SCHEMA) or len(table) != rows:
        raise CorruptFileError(
            f"item segment holds {len(table)} rows of another schema or count (manifest: {rows})", source=str(path)
        )
    return table


class SegmentWriter:
    """Writes (items, descriptors) chunks into sealed segments of `rows_per_segment` rows; never holds
    more than the chunk it is given. `close()` returns the manifest entries of the segments written."""

    def __init__(self, folder: Path, dim: int, rows_per_segment: int):
        self.folder = folder
        self.dim = dim
        self.rows_per_segment = rows_per_segment
        self.entries: list[dict] = []
        self._open: _OpenSegment | None = None
        folder.mkdir(parents=True, exist_ok=True)

    def add(self, items: pa.Table, descriptors: np.ndarray) -> None:
        descriptors = np.asarray(descriptors)
        if descriptors.ndim != 2 or descriptors.shape[1] != self.dim:
            raise InputError(
                f"descriptor chunk of shape {descriptors.shape}, the gallery holds {self.dim}-d rows",
                field="descriptors",
            )
        if len(items) != len(descriptors):
            raise InputError(f"{len(items)} items for {len(descriptors)} descriptors", field="descriptors")
        descriptors = np.ascontiguousarray(descriptors, dtype="<f4")
        start = 0
        while start < len(descriptors):
            if self._open is None:
                self._open = _OpenSegment(self.folder, ITEM_SCHEMA)
            take = min(len(descriptors) - start, self.rows_per_segment - self._open.rows)
            self._open.write(items.slice(start, take), descriptors[start : start + take])
            start += take
            if self._open.rows == self.rows_per_segment:
                self.entries.append(self._open.seal())
                self._open = None

    def close(self) -> list[dict]:
        if self._open is not None:
            self.entries.append(self._open.seal())
            self._open = None
        return self.entries

    def abort(self) -> None:
        if self._open is not None:
            self._open.discard()
            self._open = None


class _OpenSegment:
    """A segment being written under temporary names; sealing renames its files to their hashes."""

    def __init__(self, folder: Path, schema: pa.Schema):
        self.folder = folder
        stem = f".tmp-{uuid.uuid4().hex}"
        self.descriptor_path = folder / (stem + DESCRIPTORS_SUFFIX)
        self.items_path = folder / (stem + ITEMS_SUFFIX)
        self.rows = 0
        self._digest = hashlib.sha256()
        self._descriptors = open(self.descriptor_path, "wb")  # noqa: SIM115 - closed by seal/discard
        self._sink = pa.OSFile(str(self.items_path), "wb")
        self._items = pa.ipc.new_file(self._sink, schema)

    def write(self, items: pa.Table, descriptors: np.ndarray) -> None:
        data = descriptors.tobytes()
        self._descriptors.write(data)
        self._digest.update(data)
        self._items.write_table(items)
        self.rows += len(descriptors)

    def seal(self) -> dict:
        self._descriptors.flush()
        os.fsync(self._descriptors.fileno())
        self._descriptors.close()
        self._items.close()
        self._sink.close()
        with open(self.items_path, "rb") as handle:
            os.fsync(handle.fileno())
        return {
            "rows": self.rows,
            "descriptors": self._publish(self.descriptor_path, self._digest.hexdigest(), DESCRIPTORS_SUFFIX),
            "items": self._publish(self.items_path, sha256_file(self.items_path), ITEMS_SUFFIX),
        }

    def _publish(self, temporary: Path, digest: str, suffix: str) -> dict:
        final = self.folder / (digest + suffix)
        size = temporary.stat().st_size
        if final.exists():
            temporary.unlink()  # the same bytes are already stored (content addressing)
        else:
            os.replace(temporary, final)
            with _verified_lock:
                _verified.add(_identity(final))
        return {"file": final.name, "bytes": size}

    def discard(self) -> None:
        self._descriptors.close()
        try:
            self._items.close()
        except pa.ArrowException:
            pass
        self._sink.close()
        self.descriptor_path.unlink(missing_ok=True)
        self.items_path.unlink(missing_ok=True)
