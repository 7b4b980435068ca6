"""Gallery local features on disk, with an in-memory LRU of decoded ones."""

from __future__ import annotations

import hashlib
import os
import threading
from collections import OrderedDict
from collections.abc import Sequence
from pathlib import Path

from vpr.rerank.extractor import LocalFeatureExtractor
from vpr.rerank.features import LocalFeatures


class LocalFeatureCache:
    """Gallery local features on disk: <root>/<settings_id>/<2 hex>/<sha1(item key, image path)>.npz (an npz
    archive, or for compact features the packed format, LocalFeatures.to_bytes).

    Keyed by item key (the gallery's stable item identity, shared by all its versions, as descriptors
    are) together with the item's image path, so a new capture of a panorama under its old id (a gallery
    refresh writes it to a new path) never reads the old capture's features; and by the extractor's
    settings id (model id + block + resolution + keypoints + dtype + the compact format's fields: projection
    and its PCA file's hash, full_query, keypoint score), so a new model, setting or format never reads
    stale features. Writes are atomic (temp file + rename)."""

    def __init__(self, root: str | Path, extractor: LocalFeatureExtractor, memory_bytes: int = 256 << 20):
        self.extractor = extractor
        self.folder = Path(root) / extractor.settings_id
        self.hits = self.misses = 0
        self.memory_bytes = memory_bytes  # decoded features kept in memory (LRU), as a shard would
        self._memory: OrderedDict[str, LocalFeatures] = OrderedDict()
        self._memory_used = 0
        # a shard's search threads and its preparation thread share one cache: the LRU moves under a lock
        self._lock = threading.Lock()

    def _remember(self, key: str, features: LocalFeatures) -> None:
        if self.memory_bytes <= 0:
            return
        with self._lock:
            if key in self._memory:
                self._memory.move_to_end(key)
                return
            self._memory[key] = features
            self._memory_used += features.nbytes
            while self._memory_used > self.memory_bytes and self._memory:
                _, old = self._memory.popitem(last=False)
                self._memory_used -= old.nbytes

    def path(self, key: str, image: str | Path) -> Path:
        digest = hashlib.sha1(f"{key}\0{image}".encode()).hexdigest()
        return self.folder / digest[:2] / f"{digest}.npz"

    def load(self, key: str, image: str | Path) -> LocalFeatures | None:
        path = self.path(key, image)
        key = path.stem  # the memory LRU by the same identity as the disk
        with self._lock:
            cached = self._memory.get(key)
            if cached is not None:
                self._memory.move_to_end(key)
                return cached
        try:
            data = path.read_bytes()
        except FileNotFoundError:
            return None
        features = LocalFeatures.from_bytes(data, str(path))
        self._remember(key, features)
        return features

    def store(self, key: str, image: str | Path, features: LocalFeatures) -> int:
        path = self.path(key, image)
        path.parent.mkdir(parents=True, exist_ok=True)
        data = features.to_bytes()
        temporary = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        temporary.write_bytes(data)
        os.replace(temporary, path)
        self._remember(path.stem, features)
        return len(data)

    def get_many(
        self, keys: Sequence[str], paths: Sequence[str | Path], *, extract: bool = True
    ) -> list[LocalFeatures] | None:
        """Cached features for each (key, image path), extracting and storing the missing ones; without
        `extract`, None as soon as one is missing (a caller on a deadline answers without them)."""
        out = []
        for key, path in zip(keys, paths):
            features = self.load(key, path)
            if features is None:
                self.misses += 1
                if not extract:
                    return None
                features = self.extractor.extract_files([path])[0]
                self.store(key, path, features)
            else:
                self.hits += 1
            out.append(features)
        return out

    def disk_bytes(self) -> tuple[int, int]:
        """(files, bytes) under this settings id."""
        files = list(self.folder.rglob("*.npz")) if self.folder.is_dir() else []
        return len(files), sum(f.stat().st_size for f in files)
