"""Crop voting (the thesis's re-rank): an image's crops vote for the places in their top-k.

A place is a panorama (city + pano_id) or, for items that are not panorama crops, a location
(city + lat/lng). Each crop gives one vote to every distinct place among its hits; places rank
by votes, ties by their best distance. A place is reported by its best hit, so the output is an
ordinary HitList whose order is the vote order (not ascending distance).
"""

from __future__ import annotations

from vpr.errors import InputError
from vpr.v1 import common_pb2


def place_of(hit: common_pb2.Hit) -> tuple:
    item = hit.item
    if item.pano_id:
        return ("pano", item.city, item.pano_id)
    return ("at", item.city, round(item.lat, 7), round(item.lng, 7))


def vote(crop_hits: list[list[common_pb2.Hit]], k: int) -> list[common_pb2.Hit]:
    votes: dict[tuple, int] = {}
    best: dict[tuple, common_pb2.Hit] = {}
    for hits in crop_hits:
        for place in {place_of(hit) for hit in hits}:
            votes[place] = votes.get(place, 0) + 1
        for hit in hits:
            place = place_of(hit)
            if place not in best or hit.distance < best[place].distance:
                best[place] = hit
    ranked = sorted(best, key=lambda place: (-votes[place], best[place].distance))
    return [best[place] for place in ranked[:k]]


def group_crops(per_query: list[list[common_pb2.Hit]], groups: int) -> list[list[list[common_pb2.Hit]]]:
    """Split per-crop hit lists into `groups` consecutive, equal groups (one per image)."""
    if len(per_query) % groups:
        raise InputError(f"{len(per_query)} queries cannot form {groups} equal groups of crops", field="vote_groups")
    size = len(per_query) // groups
    return [per_query[i * size : (i + 1) * size] for i in range(groups)]
