"""Sequence search over one city's gallery version: its places in sequence order, and each frame's hits.

A place is a panorama (its crops share `pano_id`) or, for an image gallery, one image. Places are
ordered by the items' `seq` column (the manifest's `seq` or `frame`; a panorama takes its crops'
smallest) or, when no item has one, by the build order (the first position of each place). The order
is computed once per opened version (vectorised over the Arrow columns: an int32 per crop, 40 MB at
10^7 crops) and kept as long as the version object lives.

`sequence_city` turns query descriptors into per-frame SequenceHits through vpr.sequence: the full difference
matrix when the city has at most `full_matrix_max_places` places, else each frame's top candidates
from the index (so memory stays bounded by frames × candidates).
"""

from __future__ import annotations

import weakref
from typing import NamedTuple

import numpy as np
import pyarrow.compute as pc

from vpr.errors import InputError
from vpr.gallery.store import GalleryVersion
from vpr.pixels import THUMB_BYTES, mix_differences, pixel_differences, thumbs_from_bytes
from vpr.sequence import (
    SequenceOptions,
    SparseCosts,
    check_frames,
    contrast_enhance,
    dense_costs,
    search_frames,
    verification_bonus,
    verified_rows,
)

# Cells (frames × gallery rows) per step of the full matrix: the scratch distances stay near 16 MB.
DISTANCE_CELLS = 1 << 22
MIN_CHUNK_ROWS = 1024
# Gallery thumbnails per step of the pixel differences: 4,096 × 2 KB; the scratch (a shifted copy, the
# tiled frame, their difference) stays near 24 MB.
THUMB_CHUNK_ROWS = 4096


class SequenceHit(NamedTuple):
    """One predicted place of one frame: its nearest crop to the frame, and the line's score."""

    distance: float  # squared L2 of the frame to that crop
    position: int
    sequence_score: float


class Verified(NamedTuple):
    """One frame's spatially verified candidates (vpr.search.rerank_hits): gallery positions and inliers."""

    positions: np.ndarray
    inliers: np.ndarray


def candidate_bonuses(positions: np.ndarray, verified: Verified | None) -> np.ndarray | None:
    """Per index candidate of one frame, its verification_bonus among the frame's verified candidates (0
    for one not verified), or None when the frame was not verified."""
    if verified is None or not len(verified.positions):
        return None
    bonus = dict(zip(np.asarray(verified.positions).tolist(), verification_bonus(verified.inliers).tolist()))
    return np.array([bonus.get(p, 0.0) for p in positions.tolist()])


class GalleryOrder:
    """`place_of[position]`: the place (0..places−1, in sequence order) of each gallery position."""

    def __init__(self, place_of: np.ndarray, places: int, ordered_by: str):
        self.place_of = place_of
        self.places = places
        self.ordered_by = ordered_by  # "seq" or "build order"
        self._members: tuple[np.ndarray, np.ndarray] | None = None

    @classmethod
    def of(cls, items) -> GalleryOrder:
        """From a vpr.gallery.items.ItemTable."""
        pano = pc.fill_null(items.column("pano_id"), "")
        group = pc.if_else(pc.equal(pano, ""), items.column("key"), pano)
        # dictionary_encode numbers the groups in order of first appearance: the build order.
        encoded = pc.dictionary_encode(group).combine_chunks()
        codes = encoded.indices.to_numpy(zero_copy_only=False).astype(np.int64)
        groups = len(encoded.dictionary)
        seq = items.column("seq")
        if seq.null_count == len(seq):
            return cls(codes.astype(np.int32), groups, "build order")
        if seq.null_count:
            raise InputError(
                f"{seq.null_count} of the gallery's {len(seq)} items have no sequence position; give every "
                "item one (or none, for the build order)",
                field="seq",
            )
        values = seq.to_numpy().astype(np.int64)
        first = np.full(groups, np.iinfo(np.int64).max)
        np.minimum.at(first, codes, values)
        rank = np.empty(groups, np.int64)
        rank[np.argsort(first, kind="stable")] = np.arange(groups)
        return cls(rank[codes].astype(np.int32), groups, "seq")

    def members(self, place: int) -> np.ndarray:
        """The positions of one place (its crops). The first call sorts the positions by place (an int32
        per crop, kept: 40 MB at 10^7 crops)."""
        if self._members is None:
            order = np.argsort(self.place_of, kind="stable").astype(np.int32)
            self._members = order, np.searchsorted(self.place_of[order], np.arange(self.places + 1))
        order, starts = self._members
        return order[starts[place] : starts[place + 1]]


_ORDERS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def gallery_order(gallery: GalleryVersion) -> GalleryOrder:
    """The version's order, computed on first use and kept with the version object."""
    order = _ORDERS.get(gallery)
    if order is None:
        order = _ORDERS[gallery] = GalleryOrder.of(gallery.items)
    return order


def place_distances(gallery: GalleryVersion, queries: np.ndarray, order: GalleryOrder) -> np.ndarray:
    """(frames, places): squared L2 of each frame to each place's nearest crop, scanning the gallery's
    live rows a chunk at a time."""
    out = np.full((len(queries), order.places), np.inf, np.float32)
    q = queries.astype(np.float32)
    q_norms = (q * q).sum(axis=1)[:, None]
    start = 0
    for chunk in gallery.segments.live_chunks(max(MIN_CHUNK_ROWS, DISTANCE_CELLS // max(1, len(q)))):
        rows = np.asarray(chunk, np.float32)
        d = np.maximum(q_norms + (rows * rows).sum(axis=1)[None, :] - 2.0 * q @ rows.T, 0.0)
        # Each place's minimum over its crops in this chunk: columns grouped by place, one reduceat.
        places = order.place_of[start : start + len(rows)]
        by_place = np.argsort(places, kind="stable")
        grouped = places[by_place]
        starts = np.flatnonzero(np.r_[True, grouped[1:] != grouped[:-1]])
        nearest = np.minimum.reduceat(d[:, by_place], starts, axis=1)
        out[:, grouped[starts]] = np.minimum(out[:, grouped[starts]], nearest)
        start += len(rows)
    return out


def has_thumbnails(gallery: GalleryVersion) -> bool:
    """Every item holds a thumbnail (vpr.pixels): the gallery can be compared by pixels. Counted over the
    Arrow validity bitmaps, never by reading 2 KB an item."""
    return gallery.items.missing("thumb") == 0


def place_pixel_distances(gallery: GalleryVersion, thumbs: np.ndarray, order: GalleryOrder) -> np.ndarray:
    """(frames, places): each frame's pixel difference to each place's nearest crop (vpr.pixels), the
    gallery's thumbnails read a chunk at a time."""
    out = np.full((len(thumbs), order.places), np.inf, np.float32)
    total = len(gallery.items)
    for start in range(0, total, THUMB_CHUNK_ROWS):
        positions = np.arange(start, min(start + THUMB_CHUNK_ROWS, total))
        d = pixel_differences(thumbs, thumbs_from_bytes(gallery.items.thumbnails(positions)))
        np.minimum.at(out.T, order.place_of[positions], d.T)  # a place's crops may straddle chunks
    return out


def query_thumbs(gallery: GalleryVersion, thumbs, sequence: SequenceOptions, frames: int) -> np.ndarray | None:
    """The frames' thumbnails when this search uses pixels, else None. Pixels apply when the caller sent
    thumbnails (it does under "auto" only for tiny frames, vpr.pixels.tiny_frames) and every gallery
    item has one; "on" without gallery thumbnails is an InputError, never a silent descriptor search."""
    if thumbs is None or sequence.pixels == "off":
        if sequence.pixels == "on":
            raise InputError("pixels=on needs the frames' thumbnails", field="pixels")
        return None
    thumbs = np.asarray(thumbs, np.uint8).reshape(len(thumbs), -1)
    if thumbs.shape != (frames, THUMB_BYTES):
        raise InputError(f"{thumbs.shape} thumbnails for {frames} frames of {THUMB_BYTES} bytes", field="thumbnails")
    if not has_thumbnails(gallery):
        if sequence.pixels == "on":
            raise InputError(
                "pixels=on, but this gallery's images were not tiny: it holds no thumbnails", field="pixels"
            )
        return None
    return thumbs


def sequence_city(
    gallery: GalleryVersion,
    descriptors: np.ndarray,
    model_id: str,
    k: int,
    sequence: SequenceOptions,
    geo: tuple[tuple[float, float], float] | None = None,
    precision: int = 5,
    thumbs: np.ndarray | None = None,
    verified: list[Verified | None] | None = None,
) -> list[list[SequenceHit]]:
    """Per frame (in query order), the top `k` places of this city by sequence score, each as its crop
    nearest to that frame. `geo` ((lat, lng), radius m) limits the predictions to the circle; `precision`
    is the index's (past the full-matrix cap only). `thumbs` (frames × 2,048 uint8, vpr.pixels) adds raw
    pixel differences to the difference matrix (query_thumbs says when): over the full matrix below the
    cap, over each frame's candidates above it. `verified` (re-ranked sequences, one per frame, None for a
    frame left unverified) lowers each verified candidate's cell by sequence.verification_weight × its
    vpr.sequence.verification_bonus."""
    gallery.check_model(model_id)
    queries = np.atleast_2d(np.asarray(descriptors, np.float32))
    check_frames(len(queries))
    if queries.shape[1] != gallery.dim:
        raise InputError(f"descriptor dim {queries.shape[1]}, the gallery holds {gallery.dim}", field="descriptors")
    if verified is not None and len(verified) != len(queries):
        raise InputError(f"{len(verified)} frames' verified candidates for {len(queries)} frames", field="verified")
    thumbs = query_thumbs(gallery, thumbs, sequence, len(queries))
    order = gallery_order(gallery)
    if order.places <= sequence.full_matrix_max_places:
        return _dense(gallery, queries, k, sequence, order, geo, thumbs, verified)
    return _sparse(gallery, queries, model_id, k, sequence, order, geo, precision, thumbs, verified)


def _dense(gallery, queries, k, sequence, order, geo, thumbs, verified=None) -> list[list[SequenceHit]]:
    distances = place_distances(gallery, queries, order)
    if thumbs is not None:
        pixels = place_pixel_distances(gallery, thumbs, order)
        distances = mix_differences(distances, pixels, sequence.pixel_weight)
    if verified is not None:
        evidence = [None if v is None else (order.place_of[v.positions], v.inliers) for v in verified]
        distances = verified_rows(contrast_enhance(distances, None), evidence, sequence.verification_weight)
    allowed = None
    if geo is not None:
        inside = gallery.cells.within(geo[0][0], geo[0][1], geo[1])
        allowed = np.unique(order.place_of[np.asarray(inside, np.int64)])
    costs = dense_costs(distances, sequence, allowed)
    inside_positions = None if geo is None else set(np.asarray(inside, np.int64).tolist())
    rows = []
    for frame, result in enumerate(search_frames(costs, k, sequence)):
        row = []
        for place, score in zip(result.places, result.scores):
            members = order.members(int(place))
            if inside_positions is not None:
                members = np.array([m for m in members if int(m) in inside_positions], np.int64)
            crop_d = _crop_distances(gallery, queries[frame], members)
            best = int(np.argmin(crop_d))
            row.append(SequenceHit(float(crop_d[best]), int(members[best]), float(score)))
        rows.append(row)
    return rows


def _crop_distances(gallery, query, members) -> np.ndarray:
    rows = gallery.descriptors(members)
    return ((rows - query[None, :]) ** 2).sum(axis=1)


def _sparse(gallery, queries, model_id, k, sequence, order, geo, precision, thumbs, verified=None):
    found = gallery.search(
        queries,
        max(k, sequence.candidates),
        model_id,
        center=geo[0] if geo else None,
        radius_m=geo[1] if geo else None,
        precision=precision,
    )
    places, distances, nearest, bonuses = [], [], [], []
    for frame, row in enumerate(found):
        positions = np.array([p for _, p in row], np.int64)
        bonuses.append(None if verified is None else candidate_bonuses(positions, verified[frame]))
        d = np.array([d for d, _ in row], np.float64)
        p = order.place_of[positions].astype(np.int64) if len(positions) else np.zeros(0, np.int64)
        places.append(p)
        if thumbs is not None and len(positions):
            # Above the cap pixels only for the candidates: 2 KB each, never the whole gallery.
            pixels = pixel_differences(
                thumbs[len(distances)][None], thumbs_from_bytes(gallery.items.thumbnails(positions))
            )
            distances.append(mix_differences(d[None], pixels, sequence.pixel_weight)[0].astype(np.float64))
        else:
            distances.append(d)
        # Each candidate place's nearest crop to this frame (rows come nearest first).
        best: dict[int, tuple[float, int]] = {}
        for place, distance, position in zip(p.tolist(), d.tolist(), positions.tolist()):
            best.setdefault(place, (distance, position))
        nearest.append(best)
    costs = SparseCosts(places, distances, order.places, bonuses, sequence.verification_weight)
    rows = []
    for frame, result in enumerate(search_frames(costs, k, sequence)):
        row = []
        for place, score in zip(result.places.tolist(), result.scores.tolist()):
            found = nearest[frame].get(place)
            if found is None:  # a line carried from the frames before: the index did not return this place
                members = order.members(place)
                crop_d = _crop_distances(gallery, queries[frame], members)
                found = float(crop_d.min()), int(members[int(np.argmin(crop_d))])
            row.append(SequenceHit(found[0], found[1], float(score)))
        rows.append(row)
    return rows


def item_places(gallery: GalleryVersion, positions) -> np.ndarray:
    """Places of these positions (for callers that compare a prediction's place with a truth's)."""
    return gallery_order(gallery).place_of[np.asarray(positions, np.int64)].astype(np.int64)
