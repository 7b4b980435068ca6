"""Points of interest per city (metro stops, landmarks): the nearest one travels with every prediction."""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vpr.errors import InputError, NotFoundError
from vpr.geo import check_lat_lng, haversine_m

POI_COLUMNS = ("name", "lat", "lng", "kind")


@dataclass(frozen=True)
class NearestPoi:
    name: str
    kind: str
    distance_m: float

    @property
    def label(self) -> str:
        """The thesis's `metro` field: "Porta Nuova a 1.25 Km"."""
        return f"{self.name} a {self.distance_m / 1000:.2f} Km"


class PoiTable:
    def __init__(self, names: list[str], kinds: list[str], lat: np.ndarray, lng: np.ndarray):
        self.names, self.kinds = names, kinds
        self.lat, self.lng = np.asarray(lat, np.float64), np.asarray(lng, np.float64)

    def __len__(self) -> int:
        return len(self.names)

    def nearest(self, lat: float, lng: float) -> NearestPoi | None:
        if not self.names:
            return None
        distances = haversine_m(lat, lng, self.lat, self.lng)
        best = int(np.argmin(distances))
        return NearestPoi(self.names[best], self.kinds[best], float(distances[best]))

    def to_rows(self) -> list[dict]:
        return [
            {"name": n, "kind": k, "lat": float(a), "lng": float(b)}
            for n, k, a, b in zip(self.names, self.kinds, self.lat, self.lng)
        ]


def read_pois(path: str | Path) -> PoiTable:
    """A `name,lat,lng,kind` CSV; a bad row names its line and field."""
    path = Path(path)
    if not path.exists():
        raise NotFoundError("no such POI file", source=str(path))
    names, kinds, lats, lngs = [], [], [], []
    reader = None
    try:
        with path.open(newline="", encoding="utf-8-sig") as handle:
            reader = csv.DictReader(handle)
            missing = [c for c in ("name", "lat", "lng") if c not in (reader.fieldnames or [])]
            if missing:
                raise InputError(
                    f"missing column(s) {', '.join(missing)}; expected {','.join(POI_COLUMNS)}",
                    source=str(path),
                    line=1,
                    field=missing[0],
                )
            for line, row in enumerate(reader, start=2):
                if not (row.get("name") or "").strip():
                    raise InputError("empty name", source=str(path), line=line, field="name")
                lat, lng = check_lat_lng(row["lat"], row["lng"], source=str(path), line=line)
                names.append(row["name"].strip())
                kinds.append((row.get("kind") or "").strip())
                lats.append(lat)
                lngs.append(lng)
    except UnicodeDecodeError:
        raise InputError("not a UTF-8 text file", source=str(path)) from None
    except csv.Error as error:  # e.g. a field past the csv module's size limit
        raise InputError(
            f"not a readable CSV ({error})", source=str(path), line=reader.line_num if reader else 1
        ) from None
    return PoiTable(names, kinds, np.array(lats), np.array(lngs))


def write_pois(table: PoiTable, path: str | Path) -> None:
    with Path(path).open("w", newline="", encoding="utf-8") as handle:
        writer = csv.DictWriter(handle, fieldnames=POI_COLUMNS)
        writer.writeheader()
        for row in table.to_rows():
            writer.writerow({**row, "lat": f"{row['lat']:.7f}", "lng": f"{row['lng']:.7f}"})
