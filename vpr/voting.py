"""Crop voting (the thesis's re-rank): a query's views vote for the places among their hits.

With SearchOptions.ranking == "voting" a query is several views (vpr.views cuts them: a panorama's 7
gnomonic crops, a photo's overlapping crops, or on the thesis endpoint the files `tot_q` groups). Each view
is searched alone; each gives one vote to every distinct place among its top-k hits; places rank by votes,
ties by their best distance. A place is a panorama (city + pano_id) or, for items that are not panorama
crops, a location (city + lat/lng), and it is reported by its best hit, so a voted answer is an ordinary
hit list whose order is the vote order, not ascending distance.

This is the one implementation: the router votes its `vote_groups` here (over vpr.v1 Hits) and
vpr.search.LocalSearcher over the library's Hits; each passes how to read a hit's place.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TypeVar

from vpr.errors import InputError

H = TypeVar("H")
RANKINGS = ("distance", "voting")


def check_ranking(ranking: str) -> str:
    if ranking not in RANKINGS:
        # At most 20 characters echoed: the value may be a client's, of any length.
        raise InputError(f"{str(ranking)[:20]!r} is not allowed; allowed: {', '.join(RANKINGS)}", field="ranking")
    return ranking


def place_key(city: str, pano_id: str, lat: float, lng: float) -> tuple:
    """What counts as one place: the panorama a crop came from, else the item's position."""
    if pano_id:
        return ("pano", city, pano_id)
    return ("at", city, round(lat, 7), round(lng, 7))


def vote(
    view_hits: Sequence[Sequence[H]],
    k: int,
    place: Callable[[H], tuple],
    distance: Callable[[H], float] = lambda hit: hit.distance,
) -> list[H]:
    """One query's views' hit lists -> its top-k places by votes, ties by best distance, each as its best hit."""
    votes: dict[tuple, int] = {}
    best: dict[tuple, H] = {}
    for hits in view_hits:
        places = [place(hit) for hit in hits]
        for key in set(places):
            votes[key] = votes.get(key, 0) + 1
        for key, hit in zip(places, hits):
            if key not in best or distance(hit) < distance(best[key]):
                best[key] = hit
    ranked = sorted(best, key=lambda key: (-votes[key], distance(best[key])))
    return [best[key] for key in ranked[:k]]


def split_views(rows: Sequence[H], sizes: Sequence[int]) -> list[list[H]]:
    """Per-view rows (all queries' views, in order) -> one list per query of `sizes[i]` consecutive rows."""
    if sum(sizes) != len(rows) or any(size < 1 for size in sizes):
        raise InputError(f"{len(rows)} views cannot form queries of {list(sizes)} views", field="views")
    groups, start = [], 0
    for size in sizes:
        groups.append(list(rows[start : start + size]))
        start += size
    return groups


def equal_runs(sizes: Sequence[int], max_views: int) -> list[tuple[int, int]]:
    """(first query, query count) of consecutive queries with the same number of views, at most `max_views`
    views (and at least one query) each: the router votes over equal groups (`vote_groups`), so a batch
    mixing panoramas (7 views) with photos (3) goes as one request per run."""
    runs: list[tuple[int, int]] = []
    start = 0
    while start < len(sizes):
        end = start + 1
        while end < len(sizes) and sizes[end] == sizes[start] and (end - start + 1) * sizes[start] <= max_views:
            end += 1
        runs.append((start, end - start))
        start = end
    return runs
