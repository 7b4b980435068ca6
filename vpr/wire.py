"""Library objects ⇄ vpr.v1 protobuf messages: the one place the wire format is spelled out."""

from __future__ import annotations

import math

import numpy as np

from vpr.calibration import Calibration
from vpr.errors import CorruptFileError, InputError
from vpr.pixels import THUMB_BYTES
from vpr.poi import NearestPoi
from vpr.rerank import LocalFeatures
from vpr.search import Hit, Prediction, QueryLocalFeatures, confidences, no_match, sequence_confidences
from vpr.sequence import DEFAULT_PIXEL_WEIGHT, DEFAULT_PIXELS, SequenceOptions
from vpr.v1 import common_pb2


def descriptors_to_proto(descriptors: np.ndarray, model_id: str) -> common_pb2.DescriptorBatch:
    matrix = np.ascontiguousarray(np.atleast_2d(descriptors), dtype="<f4")
    return common_pb2.DescriptorBatch(
        data=matrix.tobytes(), count=matrix.shape[0], dim=matrix.shape[1], model_id=model_id
    )


def descriptors_from_proto(batch: common_pb2.DescriptorBatch) -> np.ndarray:
    """(count, dim) float32; refuses a batch without queries, whose byte length does not match its shape, or
    holding NaN or infinity (faiss would rank those as distances, and every confidence after them is NaN)."""
    if not batch.model_id:
        raise InputError("descriptor batch carries no model id", field="model_id")
    if batch.count == 0:
        raise InputError("descriptor batch holds no query; send at least one", field="descriptors")
    expected = batch.count * batch.dim * 4
    if batch.dim == 0 or len(batch.data) != expected:
        raise InputError(
            f"{len(batch.data)} bytes for {batch.count}×{batch.dim} float32 (needs {expected})", field="descriptors"
        )
    matrix = np.frombuffer(batch.data, dtype="<f4").reshape(batch.count, batch.dim).astype(np.float32)
    finite = np.isfinite(matrix).all(axis=1)
    if not finite.all():
        raise InputError(
            f"descriptor {int(np.flatnonzero(~finite)[0])} holds NaN or infinity; descriptors must be finite",
            field="descriptors",
        )
    return matrix


def hit_to_proto(hit: Hit) -> common_pb2.Hit:
    gallery, item = hit.gallery, hit.gallery.items.item(hit.position)
    poi = gallery.pois.nearest(item["lat"], item["lng"])
    rerank = {} if hit.score is None else {"reranked": True, "score": hit.score, "inliers": hit.inliers}
    sequence = {} if hit.sequence_score is None else {"sequenced": True, "sequence_score": hit.sequence_score}
    return common_pb2.Hit(
        distance=hit.distance,
        gallery_version=gallery.version,
        **rerank,
        **sequence,
        item=common_pb2.GalleryItem(
            key=item["key"],
            city=gallery.city,
            pano_id=item["pano_id"] or "",
            crop_index=-1 if item["crop_index"] is None else int(item["crop_index"]),
            heading=math.nan if item["heading"] is None else float(item["heading"]),
            lat=item["lat"],
            lng=item["lng"],
            date=item["date"] or "",
            image_path=item["path"],
            pano_path=item["pano_path"] or "",
            poi_name=poi.name if poi else "",
            poi_distance_m=poi.distance_m if poi else 0.0,
            poi_kind=poi.kind if poi else "",
        ),
    )


def bbox_to_proto(bbox: dict) -> common_pb2.BoundingBox:
    return common_pb2.BoundingBox(**{k: float(bbox[k]) for k in ("min_lat", "min_lng", "max_lat", "max_lng")})


def hit_confidences(hits, calibration: Calibration | None = None) -> list[int]:
    """The library's confidence formula over wire hits: by score when all were verified, else by distance
    (calibrated with the descriptor model's `calibration` when there is one)."""
    if hits and all(hit.sequenced for hit in hits):
        return sequence_confidences([hit.sequence_score for hit in hits])
    reranked = bool(hits) and all(hit.reranked for hit in hits)
    return confidences([hit.distance for hit in hits], [hit.score for hit in hits] if reranked else None, calibration)


def hit_no_match(hits, calibration: Calibration | None) -> bool | None:
    """The library's no-match flag over wire hits (their global distances, re-ranked or not)."""
    return no_match([hit.distance for hit in hits], calibration)


def predictions_from_hits(hits, rerank: bool = False, calibration: Calibration | None = None) -> list[Prediction]:
    """Router/shard hits (in rank order) → the library's Predictions, with the same confidence formula and
    no-match flag; `rerank`: re-ranking was asked for, so each prediction says whether it was verified."""
    scores = hit_confidences(hits, calibration)
    flag = hit_no_match(hits, calibration)
    predictions = []
    for rank, (hit, confidence) in enumerate(zip(hits, scores), start=1):
        item = hit.item
        has_poi = bool(item.poi_name)
        predictions.append(
            Prediction(
                rank=rank,
                city=item.city,
                item_key=item.key,
                pano_id=item.pano_id,
                crop_index=None if item.crop_index < 0 else item.crop_index,
                heading=None if math.isnan(item.heading) else item.heading,
                lat=item.lat,
                lng=item.lng,
                date=item.date,
                distance=round(float(hit.distance), 6),
                confidence=confidence,
                metro=NearestPoi(item.poi_name, item.poi_kind, item.poi_distance_m).label if has_poi else "",
                poi_name=item.poi_name,
                poi_distance_m=round(item.poi_distance_m, 1) if has_poi else None,
                image_path=item.image_path,
                pano_path=item.pano_path,
                gallery_version=hit.gallery_version,
                rerank_score=round(float(hit.score), 4) if hit.reranked else None,
                inliers=int(hit.inliers) if hit.reranked else None,
                verified=hit.reranked if rerank else None,
                no_match=flag,
                sequence_score=round(float(hit.sequence_score), 4) if hit.sequenced else None,
            )
        )
    return predictions


def local_features_to_proto(local: QueryLocalFeatures) -> common_pb2.LocalFeatureBatch:
    return common_pb2.LocalFeatureBatch(features=[f.to_bytes() for f in local.features], settings_id=local.settings_id)


def local_features_from_proto(batch: common_pb2.LocalFeatureBatch) -> QueryLocalFeatures:
    """Refuses a batch without settings id, or with an unreadable entry (named): the bytes are the caller's,
    so that is bad input (INVALID_ARGUMENT), not a corrupt file of ours (DATA_LOSS)."""
    if not batch.settings_id:
        raise InputError("local feature batch carries no settings id", field="local_features")
    try:
        features = [LocalFeatures.from_bytes(data, f"local_features[{i}]") for i, data in enumerate(batch.features)]
    except CorruptFileError as error:
        raise InputError(error.message, source=error.source, field="local_features") from None
    return QueryLocalFeatures(features, batch.settings_id)


def rerank_to_proto(local: QueryLocalFeatures, k: int) -> common_pb2.RerankRequest:
    return common_pb2.RerankRequest(queries=local_features_to_proto(local), k=k)


def sequence_to_proto(sequence: SequenceOptions, thumbs: np.ndarray | None = None) -> common_pb2.SequenceRequest:
    return common_pb2.SequenceRequest(
        length=sequence.length,
        min_speed=sequence.min_speed,
        max_speed=sequence.max_speed,
        pixels=sequence.pixels,
        pixel_weight=sequence.pixel_weight,
        thumbnails=b"" if thumbs is None else np.ascontiguousarray(thumbs, np.uint8).tobytes(),
    )


def sequence_from_proto(message: common_pb2.SequenceRequest) -> SequenceOptions:
    """The library's options, checked there (InputError names the field). Speeds travel as float32, so
    they are rounded back to the 4 decimals a client can mean (0.5, 2, 1.25 stay exact)."""
    return SequenceOptions(
        length=int(message.length),
        min_speed=round(float(message.min_speed), 4),
        max_speed=round(float(message.max_speed), 4),
        pixels=message.pixels or DEFAULT_PIXELS,
        pixel_weight=round(float(message.pixel_weight), 4) or DEFAULT_PIXEL_WEIGHT,
    )


def thumbs_from_proto(message: common_pb2.SequenceRequest) -> np.ndarray | None:
    """The frames' thumbnails (frames × THUMB_BYTES uint8), or None when none were sent; InputError when
    the bytes are not whole thumbnails (the count against the frames is checked by the search)."""
    if not message.thumbnails:
        return None
    if len(message.thumbnails) % THUMB_BYTES:
        raise InputError(f"thumbnails are {THUMB_BYTES} bytes each", field="thumbnails")
    return np.frombuffer(message.thumbnails, np.uint8).reshape(-1, THUMB_BYTES)
