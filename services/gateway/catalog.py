"""Gallery metadata for the web page and ML users, read from the shared gallery store.

The router's ListShards says what is served (versions, boxes, health); the store adds what only it
holds: item counts, the list of versions, POIs, item images, and the city's outline on the map: the convex
hull of its items' positions (a GeoJSON geometry, vpr.geo.convex_hull), computed once per version. Opened
versions are cached per city until CURRENT moves, as vpr.search.LocalSearcher does; items are looked up in
the version's columns (no per-item dict is built). Blocking (file reads): call from a thread.
"""

from __future__ import annotations

import io
import threading
from pathlib import Path

import numpy as np
from PIL import Image

from services.gateway.errors import ApiError
from vpr.errors import InputError
from vpr.gallery.store import GalleryStore, GalleryVersion, check_city
from vpr.geo import convex_hull
from vpr.images import decode_image

MEDIA_TYPES = {
    ".jpg": "image/jpeg",
    ".jpeg": "image/jpeg",
    ".png": "image/png",
    ".webp": "image/webp",
    ".bmp": "image/bmp",
    ".gif": "image/gif",
    ".tif": "image/tiff",
    ".tiff": "image/tiff",
}
POINT_FIELDS = ("key", "lat", "lng", "pano_id", "crop_index", "date")


class GalleryCatalog:
    def __init__(self, root: Path, max_pixels: int):
        self.store = GalleryStore(root)
        self.max_pixels = max_pixels
        self._open: dict[str, GalleryVersion] = {}
        self._hulls: dict[str, tuple[str, dict | None]] = {}  # city -> (version, hull)
        self._lock = threading.Lock()

    def cities(self) -> list[str]:
        return self.store.cities()

    def gallery(self, city: str) -> GalleryVersion:
        try:
            check_city(city)
        except InputError as error:
            raise ApiError(400, error.message, field="city") from None
        current = self.store.current_version(city)
        if current is None:
            raise ApiError(
                404, f"no gallery for city {city!r}; cities: {', '.join(self.cities()) or 'none'}", field="city"
            )
        with self._lock:
            cached = self._open.get(city)
            if cached is None or cached.version != current:
                cached = self._open[city] = self.store.open(city, current, items_only=True)
            return cached

    def describe(self, city: str, with_pois: bool) -> dict:
        gallery = self.gallery(city)
        entry = {
            "city": city,
            "count": len(gallery.items),
            "version": gallery.version,
            "versions": self.store.versions(city),
            "model_id": gallery.model_id,
            "bbox": gallery.bounding_box(),
            "hull": self.hull(gallery),
            "index_type": gallery.manifest.get("index_type"),
            "created_at": gallery.manifest.get("created_at"),
            "poi_count": len(gallery.pois),
        }
        if with_pois:
            entry["pois"] = gallery.pois.to_rows()
        return entry

    def hull(self, gallery: GalleryVersion) -> dict | None:
        # A version is immutable, so its hull is too: over every item once (not per listing of the cities).
        cached = self._hulls.get(gallery.city)
        if cached is None or cached[0] != gallery.version:
            cached = self._hulls[gallery.city] = (gallery.version, convex_hull(gallery.lat, gallery.lng))
        return cached[1]

    def item(self, city: str, key: str) -> dict:
        gallery = self.gallery(city)
        position = gallery.items.position_of(key)
        if position is None:
            raise ApiError(404, f"no item {key!r} in {city} {gallery.version}", field="key")
        return gallery.items.item(position)

    def image(self, city: str, key: str) -> tuple[bytes, str]:
        path = Path(self.item(city, key)["path"])
        try:
            data = path.read_bytes()
        except OSError:
            raise ApiError(404, f"the image of item {key!r} is not available on this gateway", field="key") from None
        return data, MEDIA_TYPES.get(path.suffix.lower(), "application/octet-stream")

    def thumbnail(self, city: str, key: str, size: int) -> bytes:
        data, _ = self.image(city, key)
        pixels = decode_image(data, source=key, max_pixels=self.max_pixels).pixels  # the product's one decoder
        image = Image.fromarray(pixels)
        image.thumbnail((size, size), Image.Resampling.LANCZOS)
        buffer = io.BytesIO()
        image.save(buffer, "JPEG", quality=85)
        return buffer.getvalue()

    def points(self, cities: list[str], box: tuple[float, float, float, float], limit: int) -> tuple[list[dict], bool]:
        min_lat, min_lng, max_lat, max_lng = box
        points: list[dict] = []
        truncated = False
        for city in cities:
            gallery = self.gallery(city)
            inside = np.flatnonzero(
                (gallery.lat >= min_lat)
                & (gallery.lat <= max_lat)
                & (gallery.lng >= min_lng)
                & (gallery.lng <= max_lng)
            )
            if len(points) + len(inside) > limit:
                truncated = True
                inside = inside[: limit - len(points)]
            points.extend(
                {"city": city, **{name: item[name] for name in POINT_FIELDS}} for item in gallery.items.items_at(inside)
            )
            if truncated:
                break
        return points, truncated
