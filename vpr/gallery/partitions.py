"""A city split into partitions: each partition is the rows of some of its segments, served by its own shard.

A row's partition follows from its place alone (its panorama id, else its item key), hashed with
CRC-32: the same panorama lands in the same partition in every version and every process (Python's
`hash` of a string changes from process to process), its crops stay together, and the partitions
come out about equal. Every segment holds the rows of one partition and says which in its manifest
entry, so a version's partition p is the segments tagged p, minus the version's removed rows among
them: a partition's shard maps only its own segments.
"""

from __future__ import annotations

import zlib
from pathlib import Path

import numpy as np
import pyarrow as pa

from vpr.errors import InputError
from vpr.gallery.segments import SegmentWriter

MAX_PARTITIONS = 256


def check_partitions(partitions: int) -> int:
    if isinstance(partitions, bool) or not isinstance(partitions, int) or not 1 <= partitions <= MAX_PARTITIONS:
        raise InputError(
            f"partitions must be an integer from 1 to {MAX_PARTITIONS}, not {partitions!r}", field="partitions"
        )
    return partitions


def check_partition(partition: int, partitions: int, city: str) -> int:
    if isinstance(partition, bool) or not isinstance(partition, int) or not 0 <= partition < partitions:
        raise InputError(
            f"{city} is split into {partitions} partition{'s' if partitions > 1 else ''}: "
            f"partition must be 0 to {partitions - 1}, not {partition!r}",
            field="partition",
        )
    return partition


def partitions_of(manifest: dict) -> int:
    return len(manifest.get("partitions", ())) or 1


def partition_of(items: pa.Table, partitions: int) -> np.ndarray:
    """Each row's partition: CRC-32 of its panorama id (or, without one, its key) modulo `partitions`."""
    if partitions == 1:
        return np.zeros(len(items), np.int64)
    places = [pano or key for pano, key in zip(items["pano_id"].to_pylist(), items["key"].to_pylist())]
    return np.fromiter((zlib.crc32(place.encode()) for place in places), np.int64, len(places)) % partitions


def entry_partition(entry: dict | None) -> int:
    return 0 if entry is None else int(entry.get("partition", 0))


def partition_rows(entries: list, removed: np.ndarray, partition: int) -> tuple[list, np.ndarray]:
    """Partition `partition`'s segment entries (in version order) and its removed rows, renumbered
    as rows of those entries alone."""
    chosen, dead, start, first = [], [], 0, 0
    for entry in entries:
        rows = int(entry["rows"])
        if entry_partition(entry) == partition:
            inside = removed[(removed >= start) & (removed < start + rows)]
            dead.append(inside - start + first)
            chosen.append(entry)
            first += rows
        start += rows
    return chosen, np.concatenate(dead) if dead else np.zeros(0, np.int64)


class PartitionedWriter:
    """A SegmentWriter per partition: each chunk's rows go to their partition's segments, and every
    entry `close()` returns names its partition (none is named when the city is not split)."""

    def __init__(self, folder: Path, dim: int, rows_per_segment: int, partitions: int):
        self.partitions = partitions
        self._writers = [SegmentWriter(folder, dim, rows_per_segment) for _ in range(partitions)]

    def add(self, items: pa.Table, descriptors: np.ndarray) -> None:
        if self.partitions == 1:
            self._writers[0].add(items, descriptors)
            return
        if len(items) != len(descriptors):
            raise InputError(f"{len(items)} items for {len(descriptors)} descriptors", field="descriptors")
        owner = partition_of(items, self.partitions)
        for partition in np.unique(owner):
            chosen = owner == partition
            self._writers[partition].add(items.filter(pa.array(chosen)), np.asarray(descriptors)[chosen])

    def close(self) -> list[dict]:
        if self.partitions == 1:
            return self._writers[0].close()
        return [{**entry, "partition": p} for p, writer in enumerate(self._writers) for entry in writer.close()]

    def abort(self) -> None:
        for writer in self._writers:
            writer.abort()
