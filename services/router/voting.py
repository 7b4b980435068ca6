"""Crop voting over the wire (`vote_groups`): the library's vpr.voting, reading places from vpr.v1 Hits.

The queries are the views of `vote_groups` images, consecutive and equal in count; each image's merged
per-view lists are voted by vpr.voting.vote (the one implementation, shared with vpr.search.LocalSearcher).
"""

from __future__ import annotations

from vpr import voting
from vpr.errors import InputError
from vpr.v1 import common_pb2


def place_of(hit: common_pb2.Hit) -> tuple:
    item = hit.item
    return voting.place_key(item.city, item.pano_id, item.lat, item.lng)


def vote(crop_hits: list[list[common_pb2.Hit]], k: int) -> list[common_pb2.Hit]:
    return voting.vote(crop_hits, k, place_of)


def group_crops(per_query: list[list[common_pb2.Hit]], groups: int) -> list[list[list[common_pb2.Hit]]]:
    """Split per-crop hit lists into `groups` consecutive, equal groups (one per image)."""
    if len(per_query) % groups:
        raise InputError(f"{len(per_query)} queries cannot form {groups} equal groups of crops", field="vote_groups")
    size = len(per_query) // groups
    return voting.split_views(per_query, [size] * groups)
