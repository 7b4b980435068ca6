"""Calibrated confidence and the no-match flag, per descriptor model id.

The uncalibrated confidence (vpr.search.confidences without a calibration) is a softmax over the returned
candidates alone, so it sums to 100 over them whatever they are: a flat grey photo's nearest candidate
still gets most of the mass when the others lie a little further. A calibration replaces it with the
probability that each candidate is the query's place (within 25 m), a logistic model of two distances:

    pᵢ = σ(a + b·dᵢ + c·(d_ref − dᵢ))

dᵢ is the candidate's descriptor distance and d_ref the distance of the query's 10th candidate
(`reference_rank`; its last one when fewer came back). d_ref − dᵢ says how far the candidate stands out from
the crowd of lookalikes: night or blur raise every distance of a query together, which moves dᵢ but
hardly the gap, so the gap carries what transfers between conditions (bench/calibration_suite.py shows it).
Several candidates may each be a true match (neighbouring views of one place), so the pᵢ need not sum to 1.

A candidate beyond d₀, the distance no true match reaches, gets pᵢ = 0, and a query whose best distance
d₁ lies beyond d₀ is flagged `no_match`. d₀ is fitted as the midpoint between the 99th percentile of the true matches' distances and the 1st
percentile of the best distances of queries that show no place at all (flat greys, noise). The flag is
judged by descriptor distance alone, never by the image's size (a tiny frame that matches is a legitimate
query), and it never refuses: the predictions still come back.

The fitted parameters ship in vpr/calibration.json, keyed by the descriptor's model id, written by
bench/calibration_suite.py, with the data that chose them in `fitted_on`. A model id without an entry keeps
the uncalibrated softmax and answers no_match = None (unknown), because distances of one descriptor mean
nothing for another.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from vpr.errors import InputError

PACKAGED_CALIBRATIONS = Path(__file__).with_name("calibration.json")
REFERENCE_RANK = 10  # the gateway's default k: d_ref is the 10th candidate's distance


@dataclass(frozen=True)
class Calibration:
    intercept: float  # a
    distance_weight: float  # b, per unit of squared-L2 descriptor distance
    gap_weight: float  # c, per unit of d_ref − dᵢ
    no_match_distance: float  # d₀
    reference_rank: int = REFERENCE_RANK
    fitted_on: str = ""  # which data chose the parameters (for people; nothing reads it)

    def __post_init__(self):
        for field in ("intercept", "distance_weight", "gap_weight", "no_match_distance"):
            if not math.isfinite(getattr(self, field)):
                raise InputError(f"calibration {field} must be finite, got {getattr(self, field)}", field=field)
        if self.reference_rank < 1:
            raise InputError(f"calibration reference_rank must be >= 1, got {self.reference_rank}", field="rank")

    def reference_distance(self, distances: np.ndarray) -> float:
        ordered = np.sort(distances)
        return float(ordered[min(self.reference_rank, len(ordered)) - 1])

    def probabilities(self, distances: Sequence[float]) -> np.ndarray:
        """pᵢ per candidate of one query, in the order given (re-ranked hits come in score order); 0 for a
        candidate beyond d₀."""
        d = np.asarray(distances, np.float64)
        if not len(d):
            return d
        logits = self.intercept + self.distance_weight * d + self.gap_weight * (self.reference_distance(d) - d)
        return np.where(d > self.no_match_distance, 0.0, 1 / (1 + np.exp(-logits)))

    def no_match(self, distances: Sequence[float]) -> bool:
        """True when the best distance d₁ lies beyond d₀ (or there is no candidate at all)."""
        return not len(distances) or float(np.min(distances)) > self.no_match_distance

    def to_dict(self) -> dict:
        return asdict(self)


def load_calibrations(path: str | Path) -> dict[str, Calibration]:
    """{model id: Calibration} from a JSON file of {model id: {field of Calibration: value}}."""
    path = Path(path)
    try:
        table = json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(f"calibration file {path} does not exist", field="calibration") from None
    except json.JSONDecodeError as error:
        raise InputError(f"calibration file {path} is not JSON: {error}", field="calibration") from None
    if not isinstance(table, dict):
        raise InputError(f"calibration file {path} must hold an object keyed by model id", field="calibration")
    numbers = ("intercept", "distance_weight", "gap_weight", "no_match_distance")
    calibrations = {}
    for model_id, entry in table.items():
        try:
            calibrations[model_id] = Calibration(
                *(float(entry[name]) for name in numbers),
                reference_rank=int(entry.get("reference_rank", REFERENCE_RANK)),
                fitted_on=str(entry.get("fitted_on", "")),
            )
        except (KeyError, TypeError, ValueError) as error:
            raise InputError(
                f"calibration file {path}: the entry for {model_id!r} needs numbers {', '.join(numbers)} ({error!r})",
                field="calibration",
            ) from None
    return calibrations


_packaged: dict[str, Calibration] | None = None


def packaged_calibrations() -> dict[str, Calibration]:
    """The calibrations shipped in the package (read once)."""
    global _packaged
    if _packaged is None:
        _packaged = load_calibrations(PACKAGED_CALIBRATIONS) if PACKAGED_CALIBRATIONS.exists() else {}
    return _packaged


def calibrations_with(extra: str | Path | None) -> dict[str, Calibration]:
    """The packaged calibrations, with those of the `extra` file (when given) added or replacing them."""
    return {**packaged_calibrations(), **(load_calibrations(extra) if extra else {})}


def calibration_for(model_id: str, table: Mapping[str, Calibration] | None = None) -> Calibration | None:
    """The calibration of `model_id` in `table` (default: the packaged ones), or None."""
    return (packaged_calibrations() if table is None else table).get(model_id)


def _features(distances: np.ndarray, reference_rank: int) -> np.ndarray:
    """(queries × candidates × 2): dᵢ and d_ref − dᵢ, nan where a query had fewer candidates (inf)."""
    finite = np.isfinite(distances)
    counts = finite.sum(axis=1)
    ordered = np.sort(np.where(finite, distances, np.inf), axis=1)
    reference = ordered[np.arange(len(distances)), np.minimum(reference_rank, np.maximum(counts, 1)) - 1]
    d = np.where(finite, distances, np.nan)
    return np.stack([d, reference[:, None] - d], axis=2)


def fit(distances, correct, no_place, fitted_on: str = "", reference_rank: int = REFERENCE_RANK) -> Calibration:
    """The logistic model and d₀ from a calibration set: `distances` (queries × candidates, inf for missing
    candidates), `correct` (same shape: the candidate lies within 25 m of the query's truth) and `no_place`
    (per query: an image of no place at all, such as a flat grey, used only for d₀). Maximum likelihood
    over every present candidate of the other queries with a small L2 penalty, by scipy's L-BFGS-B on
    standardised features."""
    # scipy is slow to import and only fitting needs it, not every search that reads a calibration
    from scipy.optimize import minimize  # noqa: PLC0415

    distances = np.asarray(distances, np.float64)
    correct = np.asarray(correct, bool)
    no_place = np.asarray(no_place, bool)
    if distances.ndim != 2 or correct.shape != distances.shape or no_place.shape != (len(distances),):
        raise InputError("fit needs distances and correct (queries × candidates) and no_place per query", field="fit")
    present = np.isfinite(distances)
    if (correct & ~present).any():
        raise InputError("a candidate marked correct is missing (inf)", field="correct")
    if not correct.any() or not no_place.any() or not present[:, 0].all():
        raise InputError("fit needs true matches, queries of no place, and a candidate for every query", field="fit")
    # The logistic model learns from the queries of real places; the images of no place only set d₀.
    rows = present & ~no_place[:, None]
    x = _features(distances, reference_rank)[rows]
    y = correct[rows].astype(np.float64)
    mean, scale = x.mean(axis=0), x.std(axis=0) + 1e-9
    z = np.column_stack([np.ones(len(x)), (x - mean) / scale])

    def loss(w: np.ndarray) -> float:
        logits = z @ w
        return float(np.mean(np.logaddexp(0, logits) - y * logits) + 1e-3 * np.sum(w[1:] ** 2))

    result = minimize(loss, np.zeros(3), method="L-BFGS-B")
    if not result.success:
        raise RuntimeError(f"calibration fit did not converge: {result.message}")
    weights = result.x[1:] / scale  # back from standardised features to distances
    intercept = float(result.x[0] - np.sum(weights * mean))
    true_far = float(np.percentile(distances[correct], 99))
    junk_near = float(np.percentile(distances[no_place, 0], 1))
    return Calibration(
        intercept, float(weights[0]), float(weights[1]), (true_far + junk_near) / 2, reference_rank, fitted_on
    )


def expected_calibration_error(confidence, correct, bins: int = 10) -> float:
    """ECE over `bins` equal-width bins of confidence in [0, 1]: Σ_b (n_b/N)·|accuracy_b − mean confidence_b|."""
    confidence = np.asarray(confidence, np.float64)
    correct = np.asarray(correct, np.float64)
    index = np.minimum((confidence * bins).astype(int), bins - 1)
    total = 0.0
    for b in range(bins):
        inside = index == b
        if inside.any():
            total += inside.mean() * abs(correct[inside].mean() - confidence[inside].mean())
    return float(total)
