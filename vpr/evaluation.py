"""Recall@k of predictions against ground-truth positions (or an explicit positives list)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vpr.geo import haversine_m

RECALL_AT = (1, 5, 10, 20)


@dataclass(frozen=True)
class RecallReport:
    count: int
    radius_m: float
    recall: dict[int, float]  # k -> fraction of queries with a positive in the top k
    first_positive_rank: list[int | None]  # per query, 1-based; None when no positive in the top N

    def to_dict(self) -> dict:
        return {"count": self.count, "radius_m": self.radius_m,
                "recall": {f"R@{k}": v for k, v in self.recall.items()},
                "first_positive_rank": self.first_positive_rank}


def first_positive_ranks(query_positions: np.ndarray, predicted_positions: list[np.ndarray],
                         radius_m: float) -> list[int | None]:
    """Per query, the 1-based rank of the first prediction within `radius_m` of the truth."""
    ranks: list[int | None] = []
    for (lat, lng), predicted in zip(query_positions, predicted_positions):
        predicted = np.asarray(predicted, np.float64).reshape(-1, 2)
        close = np.nonzero(haversine_m(lat, lng, predicted[:, 0], predicted[:, 1]) <= radius_m)[0]
        ranks.append(int(close[0]) + 1 if len(close) else None)
    return ranks


def recall_report(ranks: list[int | None], radius_m: float, at: tuple[int, ...] = RECALL_AT) -> RecallReport:
    count = len(ranks)
    recall = {k: (sum(1 for r in ranks if r is not None and r <= k) / count if count else 0.0) for k in at}
    return RecallReport(count=count, radius_m=radius_m, recall=recall, first_positive_rank=ranks)
