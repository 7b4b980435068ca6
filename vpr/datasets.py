"""Readers for every input format: image manifests, VPR-style file names and panorama metadata.

All of them yield `ImageRecord`s, so the gallery build and the evaluation never care where
the images came from. A bad row raises an InputError naming the file, the line and the field.
"""

from __future__ import annotations

import csv
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

from vpr.errors import InputError, NotFoundError
from vpr.geo import check_lat_lng

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".webp", ".bmp", ".tif", ".tiff")


@dataclass(frozen=True)
class ImageRecord:
    """One geo-tagged image: a gallery item, a query with ground truth, or a panorama."""

    path: str  # absolute
    lat: float
    lng: float
    city: str = ""
    date: str = ""
    heading: float | None = None
    pano_id: str = ""
    crop_index: int | None = None
    pano_path: str = ""
    # Sequence order (vpr.sequence): the manifest's `seq` column, else its `frame` column; None without.
    seq: int | None = None
    extra: dict = field(default_factory=dict, compare=False)

    @property
    def item_key(self) -> str:
        """Stable identity of a gallery item across versions (used for incremental builds)."""
        if self.pano_id and self.crop_index is not None:
            return f"{self.pano_id}_{self.crop_index}"
        return self.path


_KNOWN = ("path", "lat", "lng", "city", "date", "heading", "pano_id", "crop_index", "pano_path", "seq")
# Columns that give a record its sequence order, first found wins; `frame` also stays among the extras,
# where readers of the Gardens Point manifests have always found it.
SEQUENCE_COLUMNS = ("seq", "frame")
_SYNONYMS = {
    "lon": "lng",
    "long": "lng",
    "longitude": "lng",
    "latitude": "lat",
    "image": "path",
    "file": "path",
    "filename": "path",
    "year": "date",
    "cropped_index": "crop_index",
}


def read_manifest(csv_path: str | Path, city: str | None = None) -> list[ImageRecord]:
    """`path,lat,lng[,city,date,heading,...]`: columns found by header, unknown ones kept as extras.

    Paths are relative to the CSV. `city` names the city when there is no city column.
    """
    csv_path = Path(csv_path)
    rows = _read_csv(csv_path, required=("path", "lat", "lng"))
    base = csv_path.parent.resolve()
    records = [_record(row, line, str(csv_path), base, city) for line, row in rows]
    return records


def read_panorama_metadata(path: str | Path, city: str | None = None) -> list[ImageRecord]:
    """Panorama metadata, CSV or JSON: pano_id, lat, lng, date, city, heading[, path].

    Without a path column, the image is `panoramas/<pano_id>.jpg` or `<pano_id>.jpg` beside the file.
    """
    path = Path(path)
    base = path.parent.resolve()
    if path.suffix.lower() == ".json":
        rows = _read_json_rows(path)
    else:
        rows = _read_csv(path, required=("pano_id", "lat", "lng"))
    records = []
    seen: dict[str, int] = {}
    for line, row in rows:
        pano_id = str(row.get("pano_id", "")).strip()
        if not pano_id:
            raise InputError("missing pano_id", source=str(path), line=line, field="pano_id")
        if pano_id in seen:
            raise InputError(
                f"pano_id {pano_id!r} repeats line {seen[pano_id]}", source=str(path), line=line, field="pano_id"
            )
        seen[pano_id] = line
        if not row.get("path"):
            candidates = [base / "panoramas" / f"{pano_id}.jpg", base / f"{pano_id}.jpg"]
            # os.path.exists: False for a name no file system takes (too long, NUL), where Path.exists raises
            row["path"] = str(next((c for c in candidates if os.path.exists(c)), candidates[0]))
        records.append(_record(row, line, str(path), base, city))
    return records


def read_vpr_folder(root: str | Path, split: str) -> list[ImageRecord]:
    """Images named `@utm_east@utm_north@zone@letter@lat@lon@pano_id@...@.jpg` in `root/split/`
    (the convention of gmberton/VPR-datasets-downloader; split is `database` or `queries`)."""
    folder = Path(root) / split
    if not folder.is_dir():
        raise NotFoundError(f"no '{split}' folder", source=str(root))
    records = [
        vpr_name_record(image.name, str(image.resolve()))
        for image in sorted(p for p in folder.rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES)
    ]
    if not records:
        raise InputError("holds no images", source=str(folder))
    return records


def vpr_name_record(name: str, path: str) -> ImageRecord:
    """The record a VPR-style file name describes (`@utm_east@utm_north@zone@letter@lat@lon@pano_id@...@`);
    `path` is where the file is. Kept apart from the folder walk so the name alone can be checked."""
    fields = name.split("@")
    if len(fields) < 7:
        raise InputError(
            "name must be @utm_east@utm_north@zone@letter@lat@lon@pano_id@...@", source=path, field="filename"
        )
    lat, lng = check_lat_lng(fields[5], fields[6], source=path)
    return ImageRecord(
        path=path,
        lat=lat,
        lng=lng,
        pano_id=fields[7] if len(fields) > 8 else "",
        extra={"utm_east": fields[1], "utm_north": fields[2]},
    )


def read_images(spec: str | Path, city: str | None = None, split: str = "database") -> list[ImageRecord]:
    """Any supported dataset form: a CSV manifest, panorama metadata JSON, or a VPR-named folder."""
    spec = Path(spec)
    if spec.is_dir():
        return read_vpr_folder(spec, split)
    if not spec.exists():
        raise NotFoundError("no such file or folder", source=str(spec))
    if spec.suffix.lower() == ".json":
        return read_panorama_metadata(spec, city)
    return read_manifest(spec, city)


def _read_csv(path: Path, required: tuple[str, ...]) -> list[tuple[int, dict]]:
    try:
        with path.open(newline="", encoding="utf-8-sig") as handle:
            reader = csv.reader(handle)
            header = next(reader, None)
            if header is None:
                raise InputError("empty CSV, expected a header row", source=str(path), line=1)
            columns = [_SYNONYMS.get(h.strip().lower(), h.strip().lower()) for h in header]
            missing = [name for name in required if name not in columns]
            if missing:
                raise InputError(
                    f"missing column(s) {', '.join(missing)}; found {', '.join(header)}",
                    source=str(path),
                    line=1,
                    field=missing[0],
                )
            rows = []
            for number, values in enumerate(reader, start=2):
                if not any(v.strip() for v in values):
                    continue
                if len(values) != len(columns):
                    raise InputError(
                        f"has {len(values)} values, the header has {len(columns)}", source=str(path), line=number
                    )
                rows.append((number, {c: v.strip() for c, v in zip(columns, values)}))
            return rows
    except FileNotFoundError:
        raise NotFoundError("no such file", source=str(path)) from None
    except UnicodeDecodeError:
        raise InputError("not a UTF-8 text file", source=str(path)) from None
    except csv.Error as error:  # a field past the csv module's size limit, a NUL in some Python versions
        raise InputError(f"not a readable CSV ({error})", source=str(path), line=reader.line_num) from None


def _read_json_rows(path: Path) -> list[tuple[int, dict]]:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise NotFoundError("no such file", source=str(path)) from None
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise InputError(f"not valid JSON ({error})", source=str(path)) from None
    if isinstance(data, dict):
        data = data.get("panoramas", data.get("items"))
    if not isinstance(data, list) or not all(isinstance(row, dict) for row in data):
        raise InputError('expected a list of objects (or {"panoramas": [...]})', source=str(path))
    # "line" is the 1-based position in the list, the closest thing JSON has to a line number.
    return [(i, {_SYNONYMS.get(k.lower(), k.lower()): v for k, v in row.items()}) for i, row in enumerate(data, 1)]


def _record(row: dict, line: int, source: str, base: Path, city: str | None) -> ImageRecord:
    path = str(row.get("path", "")).strip()
    if not path:
        raise InputError("empty path", source=source, line=line, field="path")
    if "\x00" in path:  # no file system has such a name; pathlib would raise ValueError on it
        raise InputError(f"{path!r} holds a NUL character", source=source, line=line, field="path")
    lat, lng = check_lat_lng(row.get("lat"), row.get("lng"), source=source, line=line)
    heading = _optional_number(row.get("heading"), "heading", source, line)
    crop_index = _optional_number(row.get("crop_index"), "crop_index", source, line)
    if heading is not None and not -360.0 <= heading <= 360.0:
        raise InputError(f"{heading} is out of range [-360, 360]", source=source, line=line, field="heading")
    if crop_index is not None and not (crop_index >= 0 and math.isfinite(crop_index) and crop_index.is_integer()):
        raise InputError(
            f"{crop_index:g} is not allowed; a crop index is an integer from 0",
            source=source,
            line=line,
            field="crop_index",
        )
    seq_column = next((name for name in SEQUENCE_COLUMNS if str(row.get(name) or "").strip()), None)
    seq = None if seq_column is None else _sequence_number(row[seq_column], seq_column, source, line)
    return ImageRecord(
        path=str((base / path).resolve()),
        lat=lat,
        lng=lng,
        city=str(row.get("city") or city or "").strip(),
        date=str(row.get("date") or "").strip(),
        heading=heading,
        pano_id=str(row.get("pano_id") or "").strip(),
        crop_index=None if crop_index is None else int(crop_index),
        pano_path=str(row.get("pano_path") or "").strip(),
        seq=seq,
        extra={k: v for k, v in row.items() if k not in _KNOWN},
    )


def _sequence_number(value, name: str, source: str, line: int) -> int:
    """An integer sequence position (int64, as the item column stores it)."""
    number = _optional_number(value, name, source, line)
    if not (math.isfinite(number) and number.is_integer() and abs(number) < 2**53):
        raise InputError(f"{value!r} is not allowed; {name} is an integer", source=source, line=line, field=name)
    return int(number)


def _optional_number(value, name: str, source: str, line: int) -> float | None:
    if value is None or str(value).strip() == "":
        return None
    try:
        return float(value)
    except (TypeError, ValueError, OverflowError):  # JSON gives lists, objects and integers past float's range
        raise InputError(f"{value!r} is not a number", source=source, line=line, field=name) from None
