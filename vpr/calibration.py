"""Calibrated confidence and the no-match flag, per descriptor model id.

The uncalibrated confidence (vpr.search.confidences without a calibration) is a softmax over the returned
candidates alone, so it sums to 100 over them whatever they are: a flat grey photo's nearest candidate
still gets most of the mass when the others lie a little further. A calibration adds one pseudo-candidate,
"no match", at a fixed descriptor distance d₀:

    pᵢ = exp(−dᵢ/T) / (exp(−d₀/T) + Σⱼ exp(−dⱼ/T))        p_none = exp(−d₀/T) / (same sum)

T and d₀ are fitted by maximum likelihood on a calibration set whose label per query is the first returned
candidate that is a true match (within 25 m), or "none" when no returned candidate is (`fit`). pᵢ is then
the probability that candidate i is the query's place, judged by descriptor distances only, never by the
image's size or content: a tiny frame that matches is as confident as a large one. The query is flagged
`no_match` exactly when the no-match pseudo-candidate is likelier than the best candidate, that is when
the best distance d₁ > d₀. The flag never refuses: the predictions still come back.

Why this model and not more: two parameters are fitted on a few hundred queries without over-fitting, the
candidates' ranking and the uncalibrated formula's shape stay as they were (T alone changes), and d₀ has
a meaning a reader can check against `knn_d`. A margin term (d₂ − d₁) was considered; the two-parameter
model is what the bench measures (bench/calibrate_confidence.py prints its ECE against the old softmax).

The fitted parameters ship in vpr/calibration.json, keyed by the descriptor's model id, written by
bench/calibrate_confidence.py. A model id without an entry keeps the uncalibrated softmax and answers
no_match = None (unknown), because d₀ of one descriptor means nothing for another.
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


@dataclass(frozen=True)
class Calibration:
    temperature: float  # T, in squared-L2 distance units
    no_match_distance: float  # d₀: the no-match pseudo-candidate's distance
    fitted_on: str = ""  # which data chose the parameters (for people; nothing reads it)

    def __post_init__(self):
        if not (self.temperature > 0 and math.isfinite(self.temperature)):
            raise InputError(f"calibration temperature must be > 0, got {self.temperature}", field="temperature")
        if not math.isfinite(self.no_match_distance):
            raise InputError(
                f"calibration no_match_distance must be finite, got {self.no_match_distance}",
                field="no_match_distance",
            )

    def probabilities(self, distances: Sequence[float]) -> tuple[np.ndarray, float]:
        """(pᵢ per candidate, p_none) for one query's candidate distances (any order)."""
        logits = -np.append(np.asarray(distances, np.float64), self.no_match_distance) / self.temperature
        weights = np.exp(logits - logits.max())
        probabilities = weights / weights.sum()
        return probabilities[:-1], float(probabilities[-1])

    def no_match(self, distances: Sequence[float]) -> bool:
        """True when the best distance d₁ lies beyond d₀ (or there is no candidate at all)."""
        return not len(distances) or float(np.min(distances)) > self.no_match_distance

    def to_dict(self) -> dict:
        return asdict(self)


def load_calibrations(path: str | Path) -> dict[str, Calibration]:
    """{model id: Calibration} from a JSON file of {model id: {"temperature", "no_match_distance", ...}}."""
    path = Path(path)
    try:
        table = json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(f"calibration file {path} does not exist", field="calibration") from None
    except json.JSONDecodeError as error:
        raise InputError(f"calibration file {path} is not JSON: {error}", field="calibration") from None
    if not isinstance(table, dict):
        raise InputError(f"calibration file {path} must hold an object keyed by model id", field="calibration")
    calibrations = {}
    for model_id, entry in table.items():
        try:
            calibrations[model_id] = Calibration(
                float(entry["temperature"]), float(entry["no_match_distance"]), str(entry.get("fitted_on", ""))
            )
        except (KeyError, TypeError, ValueError) as error:
            raise InputError(
                f"calibration file {path}: the entry for {model_id!r} needs numbers temperature and "
                f"no_match_distance ({error!r})",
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


def negative_log_likelihood(
    temperature: float, no_match_distance: float, distances: np.ndarray, labels: np.ndarray
) -> float:
    """Mean NLL of `labels` (candidate index, or distances.shape[1] for "none") under the model; `distances`
    (queries × candidates) may hold inf where a query had fewer candidates."""
    n, k = distances.shape
    logits = np.concatenate([-distances, np.full((n, 1), -no_match_distance)], axis=1) / temperature
    top = logits.max(axis=1, keepdims=True)
    log_norm = top[:, 0] + np.log(np.exp(logits - top).sum(axis=1))
    return float(np.mean(log_norm - logits[np.arange(n), labels]))


def fit(distances, labels, fitted_on: str = "") -> Calibration:
    """Maximum-likelihood T and d₀ from a calibration set: `distances` (queries × candidates, ascending per
    row, inf for missing candidates) and `labels` (per query, the index of the first candidate that is a
    true match, or the number of candidates when none is). scipy's L-BFGS-B over (log T, d₀)."""
    # scipy is slow to import and only fitting needs it, not every search that reads a calibration
    from scipy.optimize import minimize  # noqa: PLC0415

    distances = np.asarray(distances, np.float64)
    labels = np.asarray(labels, np.int64)
    if distances.ndim != 2 or len(distances) != len(labels) or not len(labels):
        raise InputError("fit needs a (queries × candidates) distance matrix and one label per query", field="labels")
    k = distances.shape[1]
    if labels.min() < 0 or labels.max() > k:
        raise InputError(f"labels must be 0 to {k} ({k} = no true match among the candidates)", field="labels")
    matched = labels < k
    if not np.all(np.isfinite(distances[matched, labels[matched]])):
        raise InputError("a label points at a missing (inf) candidate", field="labels")
    finite = distances[np.isfinite(distances)]
    start = np.array([math.log(max(float(np.std(finite)), 1e-3)), float(np.median(finite))])
    result = minimize(
        lambda x: negative_log_likelihood(math.exp(x[0]), x[1], distances, labels),
        start,
        method="L-BFGS-B",
        bounds=[(math.log(1e-4), math.log(10.0)), (float(finite.min()) - 4.0, float(finite.max()) + 4.0)],
    )
    if not result.success:
        raise RuntimeError(f"calibration fit did not converge: {result.message}")
    return Calibration(math.exp(float(result.x[0])), float(result.x[1]), fitted_on)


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
