"""Python SDK for a remote vpr gateway (HTTP), with typed results.

    from vpr.sdk import Client
    with Client("http://127.0.0.1:8080", api_key="vpr_...") as client:
        [result] = client.search(["photo.jpg"], k=5, center=(45.0703, 7.6869), radius_m=800)
        if result.no_match:
            print("no match among the candidates")
        for p in result.predictions:
            print(p.rank, p.city, p.lat, p.lng, p.confidence, p.metro)

Errors come back as GatewayError with the gateway's envelope (status, code, message, field).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import httpx

ImageInput = str | Path | bytes


class GatewayError(Exception):
    def __init__(
        self, status: int, code: str, message: str, field: str | None = None, retry_after_s: float | None = None
    ):
        super().__init__(f"{status} {code}: {message}" + (f" (field {field})" if field else ""))
        self.status, self.code, self.message, self.field = status, code, message, field
        self.retry_after_s = retry_after_s


@dataclass(frozen=True)
class RemotePrediction:
    rank: int
    city: str
    confidence: int  # 0–100: calibrated probability of being right where the model is calibrated (vpr.calibration)
    lat: float
    lng: float
    knn_d: float  # squared L2 distance between descriptors
    pano_id: str
    cropped_index: int | None
    date: str
    metro: str  # nearest POI: "Porta Nuova a 1.25 Km"
    pano_path: str
    url: str  # a saved copy when asked for, else the gallery item's image
    item_key: str
    heading: float | None
    gallery_version: str
    poi_name: str | None = None
    poi_distance_m: float | None = None
    rerank_score: float | None = None  # with rerank=True: predictions are in descending fused score
    inliers: int | None = None
    verified: bool | None = None  # with rerank=True: False where a shard answered in global order
    sequence_score: float | None = None  # with sequence=True: predictions are in descending sequence score

    @classmethod
    def from_json(cls, data: dict) -> RemotePrediction:
        poi = data.get("poi") or {}
        return cls(
            rank=data["rank"],
            city=data["city"],
            confidence=data["confidence"],
            lat=data["lat"],
            lng=data["lng"],
            knn_d=data["knn_d"],
            pano_id=data["pano_id"],
            cropped_index=data["cropped_index"],
            date=data["date"],
            metro=data["metro"],
            pano_path=data["pano_path"],
            url=data["url"],
            item_key=data["item_key"],
            heading=data["heading"],
            gallery_version=data["gallery_version"],
            poi_name=poi.get("name"),
            poi_distance_m=poi.get("distance_m"),
            rerank_score=data.get("rerank_score"),
            inliers=data.get("inliers"),
            verified=data.get("verified"),
            sequence_score=data.get("sequence_score"),
        )


@dataclass(frozen=True)
class ShardFailure:
    city: str
    address: str
    reason: str


@dataclass(frozen=True)
class Coverage:
    asked: list[str]
    answered: list[str]
    failed: list[ShardFailure]
    hedged: int = 0

    @property
    def complete(self) -> bool:
        return not self.failed and sorted(self.asked) == sorted(self.answered)


@dataclass(frozen=True)
class QueryResult:
    query_id: int
    name: str
    predictions: list[RemotePrediction]
    coverage: Coverage
    gallery_versions: dict[str, str]
    exif_gps: tuple[float, float] | None = None
    saved_url: str | None = None
    latency_ms: dict[str, float] = field(default_factory=dict)  # per tier, for the whole request
    # True: the best distance lies beyond the model's calibrated no-match distance (the predictions still
    # come back); None: the served model has no calibration (or an older gateway did not say).
    no_match: bool | None = None
    views: int | None = None  # ranking="voting": how many views of the image voted (None: distance ranking)

    @classmethod
    def from_json(cls, data: dict, latency_ms: dict | None = None) -> QueryResult:
        query, coverage = data["query"], data["coverage"]
        gps = query.get("exif_gps")
        return cls(
            query_id=query["id"],
            name=query.get("name", ""),
            predictions=[RemotePrediction.from_json(p) for p in data["predictions"]],
            coverage=Coverage(
                coverage["asked"],
                coverage["answered"],
                [ShardFailure(**f) for f in coverage["failed"]],
                coverage.get("hedged", 0),
            ),
            gallery_versions=dict(data["gallery_versions"]),
            exif_gps=(gps["lat"], gps["lng"]) if gps else None,
            saved_url=query.get("url"),
            latency_ms=dict(latency_ms or {}),
            views=data.get("views"),
            no_match=data.get("no_match"),
        )


class Client:
    """A gateway client. `http_client` lets a caller bring its own httpx.Client (proxies, tests; its timeout applies)."""

    def __init__(self, url: str, api_key: str, *, timeout_s: float = 60.0, http_client: httpx.Client | None = None):
        self.url = url.rstrip("/")
        self.api_key = api_key
        self._own = http_client is None
        self.http = http_client or httpx.Client(timeout=timeout_s)

    def _request(self, method: str, path: str, **kwargs) -> httpx.Response:
        headers = {"X-API-Key": self.api_key, **kwargs.pop("headers", {})}
        response = self.http.request(method, f"{self.url}{path}", headers=headers, **kwargs)
        if response.status_code >= 400:
            raise _error(response)
        return response

    @staticmethod
    def _files(images: Iterable[ImageInput]) -> list[tuple[str, tuple[str, bytes, str]]]:
        files = []
        for index, image in enumerate(images):
            if isinstance(image, (bytes, bytearray, memoryview)):
                files.append(("files", (f"query{index}.jpg", bytes(image), "application/octet-stream")))
            else:
                path = Path(image)
                files.append(("files", (path.name, path.read_bytes(), "application/octet-stream")))
        if not files:
            raise ValueError("search needs at least one image")
        return files

    def search(
        self,
        paths_or_bytes: Sequence[ImageInput] | ImageInput,
        *,
        k: int = 10,
        center: tuple[float, float] | None = None,
        radius_m: float | None = None,
        cities: Sequence[str] = (),
        precision: int = 5,
        save: int = 0,
        rerank: bool = False,
        sequence: bool = False,
        sequence_length: int | None = None,
        speeds: tuple[float, float] | None = None,
        pixels: str | None = None,
        pixel_weight: float | None = None,
        ranking: str = "distance",
    ) -> list[QueryResult]:
        """One QueryResult per image, in order. `center` and `radius_m` filter only together. `rerank`
        re-ranks the top candidates by spatial verification (the cluster's shards do it). `sequence`: the
        images are the ordered frames of one drive or video, searched as a sequence (each frame by the best
        line through the `sequence_length` frames ending at it, at `speeds` (min, max) gallery places per
        frame; the gateway's defaults when None); each prediction then has a sequence_score. `pixels`
        (auto, on, off; the gateway's auto when None): raw-pixel differences for tiny frames (vpr.pixels),
        `pixel_weight` their share of the difference matrix (1: pixels alone). `ranking="voting"`: each image
        is cut into views (a panorama's 7 crops, a photo's 3) whose top-k vote for places; predictions are
        then in vote order, one per place (vpr.voting)."""
        images = [paths_or_bytes] if isinstance(paths_or_bytes, (str, Path, bytes)) else list(paths_or_bytes)
        data: dict[str, str | list[str]] = {
            "num_preds_per_query": str(k),
            "precision": str(precision),
            "num_preds_to_save": str(save),
            "rerank": "on" if rerank else "off",
            "ranking": ranking,
        }
        if center is not None:
            data["center_lat"], data["center_lng"] = str(center[0]), str(center[1])
        if radius_m is not None:
            data["radius"] = str(radius_m)
        if cities:
            data["cities"] = list(cities)
        if sequence:
            data["sequence"] = "true"
            if sequence_length is not None:
                data["sequence_length"] = str(sequence_length)
            if speeds is not None:
                data["min_speed"], data["max_speed"] = str(speeds[0]), str(speeds[1])
            if pixels is not None:
                data["pixels"] = pixels
            if pixel_weight is not None:
                data["pixel_weight"] = str(pixel_weight)
        body = self._request("POST", "/api/v1/search", data=data, files=self._files(images)).json()
        return [QueryResult.from_json(entry, body.get("latency_ms")) for entry in body["results"]]

    def embed(self, paths_or_bytes: Sequence[ImageInput]) -> tuple[list[list[float]], str]:
        """(descriptors, model id)."""
        body = self._request("POST", "/api/v1/embed", files=self._files(paths_or_bytes)).json()
        return body["descriptors"], body["model_id"]

    def cities(self) -> list[dict]:
        return self._request("GET", "/api/v1/cities", params={"pois": "false"}).json()["cities"]

    def close(self) -> None:
        if self._own:
            self.http.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _error(response: httpx.Response) -> GatewayError:
    retry = response.headers.get("retry-after")
    try:
        error = response.json()["error"]
        return GatewayError(
            response.status_code,
            error.get("code", "error"),
            error.get("message", ""),
            error.get("field"),
            float(retry) if retry else None,
        )
    except (ValueError, KeyError, TypeError):
        return GatewayError(response.status_code, "error", response.text[:500], None, float(retry) if retry else None)
