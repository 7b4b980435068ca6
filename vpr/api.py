"""The Python API. The CLI is a thin layer over this class; so are the examples in the README.

from vpr.api import VPR
vpr = VPR("var/gallery")
vpr.build("turin", panoramas="data/turin/panoramas.csv", pois="data/turin/pois.csv")
[predictions] = vpr.search(["photo.jpg"], k=5, center=(45.07, 7.68), radius_m=500)
"""

from __future__ import annotations

import json
import random
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from tqdm import tqdm

from vpr.cluster.remote import ClusterSearcher, RemoteEmbedder, wait_for_local_features, wait_for_version
from vpr.cropping import crop_records
from vpr.datasets import ImageRecord, read_images, read_panorama_metadata
from vpr.descriptor import DescriptorSpec
from vpr.embedding import Embedder
from vpr.errors import InputError
from vpr.evaluation import (
    RecallReport,
    first_positive_ranks,
    first_positive_ranks_by_path,
    git_commit,
    precision_recall,
    read_positives,
    recall_curve,
    recall_report,
    write_eval_outputs,
)
from vpr.gallery.store import BuildReport, GalleryStore, check_city
from vpr.geo import haversine_m
from vpr.images import decode_image
from vpr.models import DEFAULT_MODEL
from vpr.multiscale import DEFAULT_LONG_SIDES, parse_long_sides
from vpr.panorama import PanoramaConfig
from vpr.pixels import query_thumbnails
from vpr.poi import read_pois
from vpr.refresh import RefreshReport, refresh
from vpr.rerank import GalleryReranker, settings_for
from vpr.search import (
    EVAL_RETRY_DELAYS_S,
    LocalSearcher,
    Prediction,
    QueryLocalFeatures,
    SearchOptions,
    check_sequence_options,
    until_complete,
)
from vpr.sequence import SequenceOptions, check_frames
from vpr.views import cut_queries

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


GATEWAY_BATCH = 4  # query images per gateway request in `evaluate`


class VPR:
    def __init__(
        self,
        store: str | Path = "var/gallery",
        model: str | None = None,
        checkpoint: str | Path | None = None,
        progress: bool = True,
        embedder: Embedder | RemoteEmbedder | None = None,
        router: str | None = None,
        long_sides: Sequence[int] | str | None = None,
        engine: str = "torch",
    ):
        self.store = GalleryStore(store)
        # The descriptor: the model averaged over these long sides (vpr.multiscale; default 320+512, the
        # cluster's embedders' default too, so a store built here is served as it is); () = its input size.
        # The engine: "torch" or "onnxruntime" (vpr.forward; exported once under <store>/.onnx-cache).
        self.descriptor = DescriptorSpec(
            model_name=model or DEFAULT_MODEL,
            checkpoint=Path(checkpoint) if checkpoint else None,
            long_sides=DEFAULT_LONG_SIDES if long_sides is None else parse_long_sides(long_sides),
            engine=engine,
        )
        self.progress = progress
        self._embedder = embedder  # a given embedder (local, or the cluster's replicas) instead of the spec's
        self.router = router  # a router address: searches go through the cluster instead of this process
        self.rerank_settings = (
            None  # vpr.rerank.RerankSettings; None: the frozen ones for the descriptor (settings_for)
        )
        self._reranker = None

    @property
    def embedder(self) -> Embedder | RemoteEmbedder:
        """Loaded on first use: listing or rolling back galleries needs no model."""
        if self._embedder is None:
            self._embedder = self.descriptor.embedder(cache_dir=self.store.root / ".onnx-cache")
        return self._embedder

    # ---- galleries -------------------------------------------------------------------------
    def crop(
        self,
        panoramas: str | Path | list[ImageRecord],
        out_dir: str | Path,
        city: str | None = None,
        config: PanoramaConfig = PanoramaConfig(),
    ) -> list[ImageRecord]:
        records = read_panorama_metadata(panoramas, city) if isinstance(panoramas, (str, Path)) else panoramas
        with _Bar(self.progress, len(records), "cropping panoramas") as bar:
            return crop_records(records, out_dir, config, progress=bar)

    def build(
        self,
        city: str,
        images: str | Path | list[ImageRecord] | None = None,
        *,
        panoramas: str | Path | None = None,
        pois: str | Path | None = None,
        index_type: str = "auto",
        add: bool = False,
        retire: Sequence[str] = (),
        partitions: int | None = None,
        config: PanoramaConfig = PanoramaConfig(),
        rebuild: bool = False,
    ) -> BuildReport:
        """Publish a new version of `city` from gallery images, or from panoramas (cropped first).

        With `add`, the items join the current version's; otherwise they replace them. Either way
        only items without a stored descriptor for this model are embedded. `retire`: panorama ids of
        the current version to leave out (a record under a retired id is a new capture, embedded afresh).
        `partitions`: split the city for that many shards (vpr.gallery.partitions; default: as it is).
        `rebuild`: embed every item again; an update (`add`) under a model id other than the gallery's is
        refused without it, naming both ids.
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
            report = self.store.build(
                city,
                records,
                self.embedder,
                index_type=index_type,
                pois=poi_table,
                add_to_current=add,
                retire=retire,
                partitions=partitions,
                rebuild=rebuild,
                progress=bar,
            )
        if self.router:
            # Publishing through a cluster returns once every replica of the city serves the new version.
            wait_for_version(self.router, city, report.version)
        return report

    def remove(self, city: str, items: Sequence[str]) -> BuildReport:
        return self.store.remove(city, list(items))

    def refresh(self, city: str) -> RefreshReport:
        """Ingest what is new from `city`'s stored source and publish it (vpr.refresh)."""
        return refresh(self, city)

    def rollback(self, city: str, version: str) -> None:
        self.store.rollback(city, version)

    def gc(self, city: str, keep: int | None = None) -> list[str]:
        return self.store.gc(city, keep)

    def info(self, city: str | None = None) -> list[dict]:
        cities = [city] if city else self.store.cities()
        out = []
        for name in cities:
            gallery = self.store.open(name)
            manifest = {k: v for k, v in gallery.manifest.items() if k not in ("files", "segments")}
            segments = len(gallery.manifest.get("segments", ()))
            out.append(
                {**manifest, "versions": self.store.versions(name), "pois": len(gallery.pois), "segments": segments}
            )
        return out

    # ---- search ----------------------------------------------------------------------------
    def search(
        self,
        images: Sequence[ImageInput],
        k: int = 10,
        center: tuple[float, float] | None = None,
        radius_m: float | None = None,
        cities: Sequence[str] = (),
        precision: int = 5,
        rerank: bool = False,
        rerank_k: int = 20,
        sequence: bool | SequenceOptions = False,
        ranking: str = "distance",
    ) -> list[list[Prediction]]:
        """Top-k predictions per image, merged over the cities by descriptor distance. With `rerank`,
        the top `rerank_k` global candidates are re-ordered by spatial verification (vpr.rerank).

        With `ranking="voting"`, each image is cut into views (vpr.views: a panorama's 7 gnomonic crops, a
        photo's 3 overlapping crops), each view is searched, and places rank by how many views have them
        in their top-k, ties by best distance (vpr.voting); each place is reported by its best hit, so the
        predictions are in vote order, not ascending distance. Not with `sequence`.

        With `sequence` (True for the defaults, or a vpr.sequence.SequenceOptions: length, speeds), the
        images are the ordered frames of one drive or video, searched as a sequence: each frame's top-k
        places by the score of the best line through the frames up to it (vpr.sequence), each prediction
        with its `sequence_score`. With `rerank`, each frame's top `rerank_k` candidates are spatially
        verified first and their inliers weigh in the line search (vpr.sequence). Tiny frames (long side ≤ 128 px)
        also compare by raw pixels against a gallery of tiny images (vpr.pixels; `pixels` in the options)."""
        sequence = SequenceOptions() if sequence is True else sequence or None
        if sequence is not None and not isinstance(sequence, SequenceOptions):
            raise InputError("sequence is True, False or a vpr.sequence.SequenceOptions", field="sequence")
        options = SearchOptions(
            k=k,
            center=center,
            radius_m=radius_m,
            cities=tuple(cities),
            precision=precision,
            rerank_k=rerank_k if rerank else 0,
            ranking=ranking,
        )
        pixels = [image if isinstance(image, np.ndarray) else decode_image(image).pixels for image in images]
        if sequence is not None:
            check_sequence_options(options)
            check_frames(len(pixels))
            if rerank:
                descriptors, local = self._embed_for_rerank(pixels)
            else:
                descriptors, local = self._embed_with_bar(pixels, "embedding frames"), None
            thumbs = query_thumbnails(pixels, sequence.pixels)
            return self.searcher().search_sequence(descriptors, options, sequence, thumbs, local)
        views = None
        if options.ranking == "voting":
            pixels, views = cut_queries(pixels)
        if rerank:
            descriptors, local = self._embed_for_rerank(pixels)
        else:
            descriptors, local = self._embed_with_bar(pixels, "embedding queries"), None
        return self.searcher().search_descriptors(descriptors, options, local, views)

    def reranker(self, settings=None):
        """The GalleryReranker of this store (gallery local features cached under each city's folder).
        Local features come from the embedder's own passes, or from a local copy of the spec's model when
        embedding is remote."""
        settings = settings or self._rerank_settings()
        if self._reranker is None or self._reranker.settings != settings:
            local = self.embedder if isinstance(self.embedder, Embedder) else self.descriptor.load_model()
            self._reranker = GalleryReranker(self.store.root, local, settings)
        return self._reranker

    def _rerank_settings(self):
        return self.rerank_settings or settings_for(self.embedder.long_sides)

    def prepare_rerank(self, city: str) -> dict:
        """Extract and cache the local features of every item of `city` (what a re-ranked search would
        otherwise do lazily at its first query). Returns the disk use."""
        gallery = self.store.open(city)
        with _Bar(self.progress, len(gallery.items), f"local features {city}") as bar:
            return self.reranker().prepare(gallery, progress=bar)

    def _embed_for_rerank(self, pixels: list[np.ndarray]):
        """Descriptors and QueryLocalFeatures: from the embedder replicas when embedding is remote, else
        from the local model (one forward pass when the local features lie on the global pass)."""
        if isinstance(self.embedder, RemoteEmbedder):
            return self.embedder.embed_with_local_features(pixels)
        reranker = self.reranker()
        if reranker.extractor.embedder is self.embedder:
            descriptors, local = reranker.query_features(pixels)
            self.embedder.images_embedded += len(pixels)
        else:
            descriptors = self._embed_with_bar(pixels, "embedding queries")
            local = reranker.extractor.extract(pixels, query=True)
        return descriptors, QueryLocalFeatures(local, reranker.extractor.settings_id)

    def searcher(self, retry_incomplete: bool = False):
        """Local faiss search over the store, or the cluster's router when one is configured (which, with
        `retry_incomplete`, asks again for queries some city did not answer in time)."""
        if self.router:
            return ClusterSearcher(
                self.router, self.embedder, retry_delays_s=EVAL_RETRY_DELAYS_S if retry_incomplete else ()
            )
        return LocalSearcher(self.store, self.embedder, self.reranker)

    def _embed_with_bar(self, pixels: list[np.ndarray], description: str) -> np.ndarray:
        with _Bar(self.progress and len(pixels) > 8, len(pixels), description) as bar:
            return self.embedder.embed_pixels(pixels, progress=bar)

    def evaluate(
        self,
        queries: str | Path | list[ImageRecord],
        *,
        database: str | Path | None = None,
        city: str | None = None,
        radius_m: float = 25.0,
        k: int = 20,
        precision: int = 5,
        positives: str | Path | dict | None = None,
        rerank: bool = False,
        rerank_k: int = 20,
        out_dir: str | Path | None = None,
        name: str | None = None,
        gateway=None,
    ) -> dict:
        """Recall@k of the queries' ground truth, through the same search path as `search`.

        With `database`, it is built first as gallery `city`. Positives are the gallery items within
        `radius_m` of the query, or, with `positives` (a `query_path,positive_path` CSV or a dict), exactly
        the listed images. With `rerank`, the top `rerank_k` are re-ranked. With `out_dir`, report.json,
        report.md, recall.png and the failure report (failures.png / .html) are written there.

        With `gateway` (a vpr.sdk.Client), the queries go through the cluster's HTTP gateway with
        cities=[city] (its shards re-rank, K = the gateway's rerank_candidates); a `database` is then
        built through the cluster (this VPR's embedder replicas and router) into the shared store."""
        if gateway is not None and database is not None and not self.router:
            raise InputError(
                "building the database for a gateway evaluation goes through the cluster: give the "
                "embedder and router addresses, and the cluster's gallery store",
                field="database",
            )
        if database is not None:
            city = city or "eval"
            self.build(city, database)
        if gateway is not None and not city:
            raise InputError("an evaluation through the gateway needs the city (gallery) to search", field="city")
        records = read_images(queries, split="queries") if isinstance(queries, (str, Path)) else queries
        if positives is not None and not isinstance(positives, dict):
            positives = read_positives(positives)
        if rerank and self.router and city:
            self._wait_for_local_features(city)
        results, timing, settings_id, incomplete = self._eval_search(
            records, city, k, precision, rerank, rerank_k, gateway
        )
        results = [preds[:k] for preds in results]
        query_paths = [str(Path(r.path).resolve()) for r in records]
        if positives is not None:
            ranks = first_positive_ranks_by_path(
                query_paths, [[str(Path(p.image_path).resolve()) for p in preds] for preds in results], positives
            )
        else:
            truth = np.array([[r.lat, r.lng] for r in records]).reshape(-1, 2)
            ranks = first_positive_ranks(truth, [[(p.lat, p.lng) for p in preds] for preds in results], radius_m)
        report: RecallReport = recall_report(ranks, radius_m)
        versions = sorted({p.gallery_version for preds in results for p in preds})
        # top-1 score for the PR curve: the fused re-rank score, or minus the global distance
        # (an unverified top-1, answered while a shard was still preparing, ranks below every verified one)
        top_scores = np.array(
            [
                -np.inf if not preds else preds[0].rerank_score if preds[0].verified else -preds[0].distance
                for preds in results
            ],
            np.float64,
        )
        _, _, ap = precision_recall(top_scores, np.array([r == 1 for r in ranks]))
        n = max(len(records), 1)
        model_id = self.store.open(city).model_id if gateway else self.embedder.model_id
        out = {
            **report.to_dict(),
            "name": name or "vpr eval",
            "model_id": model_id,
            "gallery_versions": versions,
            "git_commit": git_commit(),
            "ap": ap,
            "incomplete_queries": incomplete,  # some city did not answer them, even after retries
            # re-ranked: queries with a prediction answered unverified, so a fallback never passes for re-ranking
            "unverified_queries": sum(any(p.verified is False for p in preds) for preds in results) if rerank else None,
            "positives": "explicit list" if positives is not None else f"within {radius_m:g} m",
            "settings": {
                "k": k,
                "precision": precision,
                "radius_m": radius_m,
                "city": city,
                "rerank": rerank,
                "rerank_k": rerank_k if rerank else None,
                "rerank_settings": self._rerank_settings().to_dict() if rerank else None,
                "local_settings_id": settings_id,
                "through": "gateway" if gateway else "cluster" if self.router else "local",
            },
            "timing_ms_per_query": {key.replace("_s", ""): 1000 * v / n for key, v in timing.items()},
            "recall_curve": recall_curve(ranks, max(k, 1)),
            "queries": [r.path for r in records],
            "top1": [(preds[0].lat, preds[0].lng) if preds else None for preds in results],
            "per_query": [
                {
                    "query": r.path,
                    "first_positive_rank": rank,
                    "top1": preds[0].image_path if preds else None,
                    "top1_lat_lng": [preds[0].lat, preds[0].lng] if preds else None,
                    "ranked": [p.image_path for p in preds],
                }
                for r, rank, preds in zip(records, ranks, results)
            ],
        }
        if out_dir is not None:
            out["files"] = write_eval_outputs(
                out, out_dir, self._failures(records, ranks, results, positives, city, radius_m)
            )
        return out

    def _wait_for_local_features(self, city: str) -> None:
        """Through a cluster, a re-ranked evaluation starts once the city's shards have extracted the
        gallery's local features (until then a search may do it itself and miss the router's deadline)."""
        count = max(1, self.store.manifest(city)["count"])
        with _Bar(self.progress, count, f"shards' local features {city}") as bar:
            wait_for_local_features(self.router, city, progress=bar)

    def _eval_search(self, records, city, k, precision, rerank, rerank_k, gateway):
        """Each query's predictions through the serving path, the time it took, the local settings id, and
        how many queries lack some city's answer even after retries (the cluster paths)."""
        started = time.perf_counter()
        if gateway is not None:
            results, incomplete = self._gateway_results(gateway, records, city, k, precision, rerank)
            return results, {"search_s": time.perf_counter() - started}, None, incomplete  # one request does all
        local = None
        if rerank:
            descriptors = np.zeros((len(records), self.embedder.descriptor_dim), np.float32)
            features, settings_id = [], ""
            with _Bar(self.progress, len(records), "embedding queries (+ local features)") as bar:
                for i, r in enumerate(records):
                    d, one = self._embed_for_rerank([decode_image(r.path).pixels])
                    descriptors[i], settings_id = d[0], one.settings_id
                    features.extend(one.features)
                    bar(1)
            local = QueryLocalFeatures(features, settings_id)
        else:
            with _Bar(self.progress, len(records), "embedding queries") as bar:
                descriptors = self.embedder.embed_files([r.path for r in records], progress=bar)
        timing = {"embed_s": time.perf_counter() - started}
        options = SearchOptions(
            k=k, cities=(city,) if city else (), precision=precision, rerank_k=rerank_k if rerank else 0
        )
        started = time.perf_counter()
        searcher = self.searcher(retry_incomplete=True)
        results = searcher.search_descriptors(descriptors, options, local)
        timing["search_s"] = time.perf_counter() - started  # re-ranking included: it runs in the search
        return results, timing, local.settings_id if local else None, getattr(searcher, "incomplete_queries", 0)

    def _gateway_results(self, client, records, city, k, precision, rerank) -> tuple[list[list[Prediction]], int]:
        """Predictions of each query through the gateway (vpr.sdk.Client), a few images per request, and
        the count of queries still incomplete after retries; item keys map back to image paths through
        the (shared) gallery store."""
        items = self.store.open(city).items
        results, incomplete = [], 0
        with _Bar(self.progress, len(records), "searching through the gateway") as bar:
            for start in range(0, len(records), GATEWAY_BATCH):
                batch = [r.path for r in records[start : start + GATEWAY_BATCH]]
                answers, complete = until_complete(
                    lambda: client.search(batch, k=k, cities=[city], precision=precision, rerank=rerank),
                    lambda found: all(answer.coverage.complete for answer in found),
                )
                incomplete += 0 if complete else len(batch)
                for answer in answers:
                    found = items.items_at(items.positions_where("key", [p.item_key for p in answer.predictions]))
                    paths = {item["key"]: item["path"] for item in found}
                    results.append(
                        [
                            Prediction(
                                rank=p.rank,
                                city=p.city,
                                item_key=p.item_key,
                                pano_id=p.pano_id,
                                crop_index=p.cropped_index,
                                heading=p.heading,
                                lat=p.lat,
                                lng=p.lng,
                                date=p.date,
                                distance=p.knn_d,
                                confidence=p.confidence,
                                metro=p.metro,
                                poi_name=p.poi_name or "",
                                poi_distance_m=p.poi_distance_m,
                                image_path=paths.get(p.item_key, p.url),
                                pano_path=p.pano_path,
                                gallery_version=p.gallery_version,
                                rerank_score=p.rerank_score,
                                inliers=p.inliers,
                                verified=p.verified,
                                no_match=answer.no_match,
                            )
                            for p in answer.predictions
                        ]
                    )
                bar(len(batch))
        return results, incomplete

    def _failures(self, records, ranks, results, positives, city, radius_m) -> list[dict]:
        """Rows for the failure report: each query whose top-1 is wrong, its top-1, and its true match
        (the first listed positive, or the gallery item nearest to the query's position)."""
        galleries = [self.store.open(name).items for name in ([city] if city else self.store.cities())]
        lat = np.concatenate([items.lat for items in galleries])
        lng = np.concatenate([items.lng for items in galleries])
        rows = []
        for r, rank, preds in zip(records, ranks, results):
            if rank == 1:
                continue
            if positives is not None:
                listed = sorted(positives.get(str(Path(r.path).resolve()), ()))
                truth, caption = (listed[0] if listed else None), "listed positive"
            else:
                d = haversine_m(r.lat, r.lng, lat, lng)
                j = int(np.argmin(d)) if len(lat) else -1
                truth = _nth_item(galleries, j)["path"] if j >= 0 else None
                caption = f"true: {Path(truth).name} ({d[j]:.0f} m)" if j >= 0 else "no gallery item"
            top = preds[0] if preds else None
            off = haversine_m(r.lat, r.lng, top.lat, top.lng) if top else float("nan")
            rows.append(
                {
                    "query": r.path,
                    "top1": top.image_path if top else None,
                    "truth": truth,
                    "query_caption": f"{Path(r.path).name} (rank {rank or '>' + str(len(preds))})",
                    "top1_caption": f"top-1: {Path(top.image_path).name} ({float(off):.0f} m)" if top else "-",
                    "truth_caption": caption,
                }
            )
        return rows

    def chance_rate(
        self, records: list[ImageRecord], radius_m: float = 25.0, seed: int = 0, cities: Sequence[str] = ()
    ) -> float:
        """Top-1 rate of a random prediction: one gallery item drawn uniformly per query."""
        rng = random.Random(seed)
        galleries = [self.store.open(name).items for name in (cities or self.store.cities())]
        lat = np.concatenate([items.lat for items in galleries])
        lng = np.concatenate([items.lng for items in galleries])
        picks = [rng.randrange(len(lat)) for _ in records]
        truth = np.array([[r.lat, r.lng] for r in records])
        ranks = first_positive_ranks(truth, [[(lat[p], lng[p])] for p in picks], radius_m)
        return recall_report(ranks, radius_m, at=(1,)).recall[1]


def _nth_item(galleries: list, n: int) -> dict:
    """Item `n` of the galleries' item tables taken one after the other."""
    for items in galleries:
        if n < len(items):
            return items.item(n)
        n -= len(items)
    raise IndexError(n)


def dump_json(data) -> str:
    return json.dumps(data, indent=2, default=lambda o: o.to_dict() if hasattr(o, "to_dict") else str(o))
