"""The Python API. The CLI is a thin layer over this class; so are the examples in the README.

    from vpr.api import VPR
    vpr = VPR("var/gallery")
    vpr.build("turin", panoramas="data/turin/panoramas.csv", pois="data/turin/pois.csv")
    [predictions] = vpr.search(["photo.jpg"], k=5, center=(45.07, 7.68), radius_m=500)
"""

from __future__ import annotations

import json
import random
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from tqdm import tqdm

from vpr.cropping import crop_records
from vpr.datasets import ImageRecord, read_images, read_panorama_metadata
from vpr.embedding import ImageEmbedder
from vpr.errors import InputError
from vpr.evaluation import RecallReport, first_positive_ranks, recall_report
from vpr.gallery.store import BuildReport, GalleryStore, check_city
from vpr.images import decode_image
from vpr.panorama import PanoramaConfig
from vpr.poi import read_pois
from vpr.search import LocalSearcher, Prediction, SearchOptions

ImageInput = str | Path | bytes | np.ndarray


class _Bar:
    """A tqdm bar as a `progress(n)` callback; silent when progress is off."""

    def __init__(self, enabled: bool, total: int, description: str):
        self.bar = tqdm(total=total, desc=description, unit="img", disable=not enabled, leave=False)

    def __call__(self, count: int) -> None:
        self.bar.update(count)

    def __enter__(self):
        return self

    def __exit__(self, *_):
        self.bar.close()


class VPR:
    def __init__(self, store: str | Path = "var/gallery", model: str | None = None,
                 checkpoint: str | Path | None = None, batch_size: int = 16, progress: bool = True,
                 embedder: ImageEmbedder | None = None, router: str | None = None):
        self.store = GalleryStore(store)
        self.model_name = model
        self.checkpoint = checkpoint
        self.batch_size = batch_size
        self.progress = progress
        self._embedder = embedder  # anything with model_id, descriptor_dim, embed_pixels, embed_files
        self.router = router  # a router address: searches go through the cluster instead of this process

    @property
    def embedder(self) -> ImageEmbedder:
        """Loaded on first use: listing or rolling back galleries needs no model."""
        if self._embedder is None:
            from vpr.models import DEFAULT_MODEL, load_model
            self._embedder = ImageEmbedder(load_model(self.model_name or DEFAULT_MODEL, self.checkpoint),
                                           self.batch_size)
        return self._embedder

    # ---- galleries -------------------------------------------------------------------------
    def crop(self, panoramas: str | Path | list[ImageRecord], out_dir: str | Path, city: str | None = None,
             config: PanoramaConfig = PanoramaConfig()) -> list[ImageRecord]:
        records = read_panorama_metadata(panoramas, city) if isinstance(panoramas, (str, Path)) else panoramas
        with _Bar(self.progress, len(records), "cropping panoramas") as bar:
            return crop_records(records, out_dir, config, progress=bar)

    def build(self, city: str, images: str | Path | list[ImageRecord] | None = None, *,
              panoramas: str | Path | None = None, pois: str | Path | None = None, index_type: str = "flat",
              add: bool = False, config: PanoramaConfig = PanoramaConfig()) -> BuildReport:
        """Publish a new version of `city` from gallery images, or from panoramas (cropped first).

        With `add`, the items join the current version's; otherwise they replace them. Either way
        only items without a stored descriptor for this model are embedded.
        """
        check_city(city)
        if (images is None) == (panoramas is None):
            raise InputError("give either images (a manifest or records) or panoramas", field="images")
        if panoramas is not None:
            records = self.crop(panoramas, self.store.city_dir(city), city, config)
        elif isinstance(images, (str, Path)):
            records = read_images(images, city)
        else:
            records = list(images)
        poi_table = read_pois(pois) if pois else None
        with _Bar(self.progress, len(records), f"embedding {city}") as bar:
            report = self.store.build(city, records, self.embedder, index_type=index_type, pois=poi_table,
                                      add_to_current=add, progress=bar)
        if self.router:
            # Publishing through a cluster returns once every replica of the city serves the new version.
            from services.remote import wait_for_version
            wait_for_version(self.router, city, report.version)
        return report

    def remove(self, city: str, items: Sequence[str]) -> BuildReport:
        return self.store.remove(city, list(items))

    def rollback(self, city: str, version: str) -> None:
        self.store.rollback(city, version)

    def gc(self, city: str, keep: int | None = None) -> list[str]:
        return self.store.gc(city, keep)

    def info(self, city: str | None = None) -> list[dict]:
        cities = [city] if city else self.store.cities()
        out = []
        for name in cities:
            gallery = self.store.open(name)
            manifest = {k: v for k, v in gallery.manifest.items() if k != "files"}
            out.append({**manifest, "versions": self.store.versions(name), "pois": len(gallery.pois)})
        return out

    # ---- search ----------------------------------------------------------------------------
    def search(self, images: Sequence[ImageInput], k: int = 10, center: tuple[float, float] | None = None,
               radius_m: float | None = None, cities: Sequence[str] = (), precision: int = 5) -> list[list[Prediction]]:
        """Top-k predictions per image, merged over the cities by descriptor distance."""
        options = SearchOptions(k=k, center=center, radius_m=radius_m, cities=tuple(cities), precision=precision)
        pixels = [image if isinstance(image, np.ndarray) else decode_image(image).pixels for image in images]
        descriptors = self._embed_with_bar(pixels, "embedding queries")
        return self.searcher().search_descriptors(descriptors, options)

    def searcher(self):
        """Local faiss search over the store, or the cluster's router when one is configured."""
        if self.router:
            from services.remote import ClusterSearcher  # the network path, only when asked for
            return ClusterSearcher(self.router, self.embedder)
        return LocalSearcher(self.store, self.embedder)

    def _embed_with_bar(self, pixels: list[np.ndarray], description: str) -> np.ndarray:
        with _Bar(self.progress and len(pixels) > 8, len(pixels), description) as bar:
            return self.embedder.embed_pixels(pixels, progress=bar)

    def evaluate(self, queries: str | Path | list[ImageRecord], *, database: str | Path | None = None,
                 city: str | None = None, radius_m: float = 25.0, k: int = 20, precision: int = 5) -> dict:
        """Recall@k of the queries' ground truth. With `database`, it is built first as gallery `city`."""
        if database is not None:
            city = city or "eval"
            self.build(city, database)
        records = read_images(queries, split="queries") if isinstance(queries, (str, Path)) else queries
        with _Bar(self.progress, len(records), "embedding queries") as bar:
            descriptors = self.embedder.embed_files([r.path for r in records], progress=bar)
        options = SearchOptions(k=k, cities=(city,) if city else (), precision=precision)
        results = self.searcher().search_descriptors(descriptors, options)
        truth = np.array([[r.lat, r.lng] for r in records])
        ranks = first_positive_ranks(truth, [[(p.lat, p.lng) for p in preds] for preds in results], radius_m)
        report: RecallReport = recall_report(ranks, radius_m)
        versions = sorted({p.gallery_version for preds in results for p in preds})
        return {**report.to_dict(), "model_id": self.embedder.model_id, "gallery_versions": versions,
                "queries": [r.path for r in records],
                "top1": [(preds[0].lat, preds[0].lng) if preds else None for preds in results]}

    def chance_rate(self, records: list[ImageRecord], radius_m: float = 25.0, seed: int = 0,
                    cities: Sequence[str] = ()) -> float:
        """Top-1 rate of a random prediction: one gallery item drawn uniformly per query."""
        rng = random.Random(seed)
        items = [item for name in (cities or self.store.cities()) for item in self.store.open(name).items]
        picks = [rng.choice(items) for _ in records]
        truth = np.array([[r.lat, r.lng] for r in records])
        ranks = first_positive_ranks(truth, [[(p["lat"], p["lng"])] for p in picks], radius_m)
        return recall_report(ranks, radius_m, at=(1,)).recall[1]


def dump_json(data) -> str:
    return json.dumps(data, indent=2, default=lambda o: o.to_dict() if hasattr(o, "to_dict") else str(o))
