"""The embedder's cache of recent descriptors, by image (vpr.cluster.cache: Redis shared by the replicas,
or an in-process LRU).

A photo sent again, the same file bytes or the same pixels, is answered without decoding it or running
its forward passes: the router's cache is keyed by descriptors, so without this one a repeated search
still paid the embedder, most of its time. The key is the sha256 of the model id (which names the
projection and the scales) and the image; the entry is the descriptor and the file's EXIF position.
Requests for local features (re-ranking) are not cached: their features are of another size.
"""

from __future__ import annotations

import hashlib
import struct

import numpy as np
from prometheus_client import Counter

from vpr.cluster.cache import Cache
from vpr.cluster.cache import make_cache as make_shared_cache
from vpr.v1 import embedder_pb2

CACHE_HITS = Counter("vpr_embedder_cache_hits_total", "images whose descriptor came from the cache")
CACHE_MISSES = Counter("vpr_embedder_cache_misses_total", "images looked up in the cache and embedded")
CACHE_ERRORS = Counter("vpr_embedder_cache_errors_total", "descriptor cache operations that failed (Redis down)")

_EXIF = struct.Struct("<?dd")  # present, lat, lng


def image_key(model_id: str, image: embedder_pb2.ImageInput) -> str | None:
    """The image's cache key; None for an input that is neither bytes nor pixels (refused later)."""
    digest = hashlib.sha256(model_id.encode() + b"\x00")
    source = image.WhichOneof("source")
    if source == "encoded":
        digest.update(b"encoded\x00" + image.encoded)
    elif source == "pixels":
        digest.update(b"pixels\x00" + struct.pack("<II", image.pixels.height, image.pixels.width))
        digest.update(image.pixels.data)
    else:
        return None
    return digest.hexdigest()


def pack(row: np.ndarray, exif_gps: tuple[float, float] | None) -> bytes:
    lat, lng = exif_gps or (0.0, 0.0)
    return _EXIF.pack(exif_gps is not None, lat, lng) + np.ascontiguousarray(row, np.float32).tobytes()


def unpack(value: bytes, dim: int) -> tuple[np.ndarray, tuple[float, float] | None] | None:
    """(descriptor, EXIF position) of an entry; None for one of another size (another writer's), a miss."""
    if len(value) != _EXIF.size + 4 * dim:
        return None
    present, lat, lng = _EXIF.unpack_from(value)
    return np.frombuffer(value, np.float32, dim, _EXIF.size).copy(), ((lat, lng) if present else None)


def descriptor_cache(settings) -> Cache:
    return make_shared_cache(settings, name="embedder cache", errors=CACHE_ERRORS)
