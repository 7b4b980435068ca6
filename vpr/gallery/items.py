"""Gallery item metadata as Arrow columns: one table per segment, never a Python dict per item.

At 10^7 crops a list of dicts costs gigabytes of Python objects; Arrow columns memory-mapped from
the segment files cost page cache only, and key or panorama look-ups run vectorised (pyarrow.compute)
instead of through a dict built at load time. Callers that answer per hit ask for one item as a dict.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from vpr.datasets import ImageRecord
from vpr.errors import InputError

ITEM_SCHEMA = pa.schema(
    [
        pa.field("key", pa.string(), nullable=False),
        pa.field("path", pa.string(), nullable=False),
        pa.field("lat", pa.float64(), nullable=False),
        pa.field("lng", pa.float64(), nullable=False),
        pa.field("city", pa.string()),
        pa.field("date", pa.string()),
        pa.field("heading", pa.float64()),
        pa.field("pano_id", pa.string()),
        pa.field("crop_index", pa.int64()),
        pa.field("pano_path", pa.string()),
        pa.field("seq", pa.int64()),  # sequence order (vpr.sequence_gallery); null: the build order
        # Tiny images only: the patch-normalised grey thumbnail (vpr.pixels, 2 KB) for raw-pixel sequence
        # search; null for a bigger image. Derived from the image, like the descriptor: not metadata.
        pa.field("thumb", pa.binary()),
    ]
)
DERIVED = ("thumb",)  # columns a build computes from the image; compared items match without them
# Segments written before the `seq` column hold every column but it and `thumb`; before `thumb`, all
# but it. They read as null there.
SCHEMA_BEFORE_THUMB = pa.schema([f for f in ITEM_SCHEMA if f.name != "thumb"])
SCHEMA_BEFORE_SEQ = pa.schema([f for f in SCHEMA_BEFORE_THUMB if f.name != "seq"])
REQUIRED = ("key", "path", "lat", "lng")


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
        "seq": record.seq,
        "thumb": None,  # filled by the build from the image (vpr.pixels.file_thumbnail)
    }


def item_table(items: list[dict] | pa.Table) -> pa.Table:
    """Item dicts (or a table with the item columns) as a table of ITEM_SCHEMA; InputError names a
    missing required column or value."""
    if isinstance(items, pa.Table):
        missing = [name for name in REQUIRED if name not in items.column_names]
        if missing:
            raise InputError("the item table lacks a required column", field=missing[0])
        columns = [
            items[f.name].cast(f.type) if f.name in items.column_names else pa.nulls(len(items), f.type)
            for f in ITEM_SCHEMA
        ]
        table = pa.Table.from_arrays(columns, schema=ITEM_SCHEMA)
    else:
        try:
            table = pa.Table.from_pylist(list(items), schema=ITEM_SCHEMA)
        except (pa.ArrowInvalid, pa.ArrowTypeError) as error:
            raise InputError(f"items do not fit the item columns ({error})", field="items") from None
    for name in REQUIRED:
        if table[name].null_count:
            raise InputError("an item lacks this value", field=name)
    return table


def null_safe_equal(left: pa.Table, right: pa.Table) -> np.ndarray:
    """Per row, True where every item column of `left` equals `right`'s (two nulls are equal)."""
    same = np.ones(len(left), bool)
    for name in ITEM_SCHEMA.names:
        if name in DERIVED:
            continue
        a, b = left[name], right[name]
        equal = pc.fill_null(pc.equal(a, b), False)
        both_null = pc.and_(pc.is_null(a), pc.is_null(b))
        same &= pc.or_(equal, both_null).to_numpy(zero_copy_only=False)
    return same


class ItemTable:
    """The items of one version, by position (what the index returns): vectorised columns, and one
    item as a dict for callers that answer per hit.

    `table` holds every row of the version's segments, removed ones included (segments are shared
    between versions); `rows` (a RowMap) maps positions to those rows without copying the table.
    """

    def __init__(self, table: pa.Table, rows):
        self.table = table
        self.rows = rows
        self._lat_lng: tuple[np.ndarray, np.ndarray] | None = None

    def __len__(self) -> int:
        return self.rows.count

    def column(self, name: str) -> pa.ChunkedArray:
        """One column over the positions (zero-copy when the version removed nothing)."""
        if name not in ITEM_SCHEMA.names:
            raise InputError(f"no item column {name!r}; columns: {', '.join(ITEM_SCHEMA.names)}", field="column")
        if not len(self.rows.removed):
            return self.table[name]
        return self.table[name].take(pa.array(self.rows.physical(np.arange(self.rows.count))))

    @property
    def lat(self) -> np.ndarray:
        return self._coordinates()[0]

    @property
    def lng(self) -> np.ndarray:
        return self._coordinates()[1]

    def _coordinates(self) -> tuple[np.ndarray, np.ndarray]:
        if self._lat_lng is None:
            self._lat_lng = tuple(self.column(name).to_numpy().astype(np.float64) for name in ("lat", "lng"))
        return self._lat_lng

    def item(self, position: int) -> dict:
        if not 0 <= position < len(self):
            raise IndexError(f"position {position} is outside the gallery's {len(self)} items")
        return self._metadata(self.table.slice(int(self.rows.physical(np.array([position]))[0]), 1)).to_pylist()[0]

    def items_at(self, positions) -> list[dict]:
        positions = np.asarray(positions, np.int64)
        if len(positions) and (positions.min() < 0 or positions.max() >= len(self)):
            raise IndexError(f"positions outside the gallery's {len(self)} items")
        return self._metadata(self.table.take(pa.array(self.rows.physical(positions)))).to_pylist()

    @staticmethod
    def _metadata(table: pa.Table) -> pa.Table:
        """Rows as answers see them: the derived columns (2 KB thumbnails) stay in the store."""
        return table.drop_columns([name for name in DERIVED if name in table.column_names])

    def missing(self, name: str) -> int:
        """How many positions have no value in column `name`: the table's nulls less the removed rows'
        (no copy of the column, which a version with removed rows would otherwise take in full)."""
        column = self.table[name]
        if not column.null_count or not len(self.rows.removed):
            return column.null_count
        removed = column.take(pa.array(self.rows.removed))
        return column.null_count - removed.null_count

    def thumbnails(self, positions) -> list[bytes | None]:
        """The stored thumbnails (vpr.pixels) of these positions; None where an item has none."""
        positions = np.asarray(positions, np.int64)
        return self.table["thumb"].take(pa.array(self.rows.physical(positions))).to_pylist()

    def iter_items(self, batch: int = 4096) -> Iterator[dict]:
        """Every item in position order, `batch` dicts at a time (for jobs that visit each one)."""
        for start in range(0, len(self), batch):
            yield from self.items_at(np.arange(start, min(start + batch, len(self))))

    def positions_where(self, name: str, values) -> np.ndarray:
        """Sorted positions whose column `name` holds one of `values`."""
        if name not in ITEM_SCHEMA.names:
            raise InputError(f"no item column {name!r}; columns: {', '.join(ITEM_SCHEMA.names)}", field="column")
        if isinstance(values, pa.ChunkedArray):
            values = values.combine_chunks()
        value_set = (values if isinstance(values, pa.Array) else pa.array(list(values))).cast(
            ITEM_SCHEMA.field(name).type
        )
        matches = pc.fill_null(pc.is_in(self.table[name], value_set=value_set), False)
        return self.rows.live(np.flatnonzero(matches.to_numpy(zero_copy_only=False)))

    def position_of(self, key: str) -> int | None:
        found = self.positions_where("key", [key])
        return int(found[0]) if len(found) else None
