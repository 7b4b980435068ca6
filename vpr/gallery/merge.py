"""Merging per-city (per-shard) top-k lists into one: exact, by distance."""

from __future__ import annotations

import heapq
import itertools
from collections.abc import Iterable


def merge_top_k(ranked_lists: Iterable[list], k: int, distance=lambda hit: hit[0]) -> list:
    """The k smallest-distance hits over lists that are each already sorted ascending.

    Equal to one exact search over the union, because every list holds its own top-k.
    """
    return list(itertools.islice(heapq.merge(*ranked_lists, key=distance), max(0, k)))
