"""Distractor descriptors for the scale benchmarks (issue 12, item 5): a generator fitted to real descriptors.

A probabilistic PCA in the descriptors' full dimension: the real rows' mean, their top `rank` principal
directions with their variances, and isotropic noise of the remaining variance in every other direction
(so the rows are not confined to the PCA space, which no compression could lose), then L2-normalised as
served descriptors are. Independent draws of it have no near neighbours, unlike a gallery, where the
next panorama along a street looks much like this one; so rows come in streets of STREET rows, each a
step of an AR(1) walk in that distribution (row t+1 = ρ·row t + √(1−ρ²)·fresh, which keeps every row's
distribution), with ρ fitted so that the median nearest-neighbour distance of generated rows matches a
fitted gallery's. It is seeded chunk by chunk: chunk i is always the same rows, so a brute force over
10^7 of them regenerates its chunks instead of storing 51 GB. `bench/bench_distractors.py` checks how real
its rows look before any benchmark trusts them.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vpr.geo import haversine_m
from vpr.multiscale import combine_scales
from vpr.training.synthetic_data import training_cities

CHUNK_ROWS = 1 << 16
STREET = 32  # rows per street walk
FIT_SEEDS = (1000, 1001, 1002, 1003)  # synthetic training cities: never a benchmark's or a demo's
# write_city's default, at which the demo's and the suite's galleries are rendered: crops cut from smaller
# panoramas are blurrier, and so lie farther from their neighbours than a served gallery's crops do
FIT_PANO_HEIGHT = 1792


@dataclass(frozen=True)
class DistractorGenerator:
    mean: np.ndarray  # (D,)
    components: np.ndarray  # (rank, D), orthonormal rows
    scales: np.ndarray  # (rank,): the standard deviation along each component
    residual_sigma: float  # per dimension, in the directions the components leave out
    rho: float = 0.0  # the median street's step correlation (0: independent rows)
    spread: float = 0.0  # a street's 1 − ρ is the median's times exp(spread · a standard normal)
    seed: int = 0
    parts: int = 1  # equal slices of a row L2-normalised each: a row of several scales' descriptors

    @classmethod
    def fit(
        cls,
        descriptors: np.ndarray,
        rank: int = 128,
        seed: int = 0,
        gallery: np.ndarray | None = None,
        parts: int = 1,
    ) -> DistractorGenerator:
        """Fitted to `descriptors`; the streets' ρ to `gallery` (default: the same rows), the rows the
        distractors stand for: a gallery's crops lie closer together than photos taken anywhere. With
        `parts` > 1 a row is that many unit descriptors side by side (each scale's, before the projection
        a compact space applies to each of them), and each slice is normalised on its own; the streets
        then match the gallery's neighbours in the served space (`served`), where searches happen."""
        x = np.asarray(descriptors, np.float64)
        if x.ndim != 2 or len(x) <= rank:
            raise ValueError(f"fitting rank {rank} needs more than {rank} rows of (n, D), got {x.shape}")
        mean = x.mean(0)
        _, singular, vt = np.linalg.svd(x - mean, full_matrices=False)
        variances = singular**2 / (len(x) - 1)
        dim = x.shape[1]
        # the variance left after the top components, spread over the dimensions they leave out
        residual = variances[rank:].sum() / max(1, dim - rank)
        generator = cls(
            mean.astype(np.float32),
            vt[:rank].astype(np.float32),
            np.sqrt(np.maximum(variances[:rank] - residual, 0)).astype(np.float32),
            float(np.sqrt(residual)),
            seed=seed,
            parts=parts,
        )
        real = np.asarray(descriptors if gallery is None else gallery, np.float32)
        return _fit_streets(generator, generator.served(real))

    def with_streets(self, rho: float, spread: float) -> DistractorGenerator:
        return dataclasses.replace(self, rho=rho, spread=spread)

    @property
    def dim(self) -> int:
        return len(self.mean)

    def served(self, rows: np.ndarray) -> np.ndarray:
        """(n, dim) rows → the served descriptors: with several parts, their combination (combine_scales)."""
        if self.parts == 1:
            return rows
        return combine_scales(rows.reshape(len(rows), self.parts, -1))

    def chunk(self, number: int, rows: int = CHUNK_ROWS) -> np.ndarray:
        """Chunk `number`'s rows, (rows, D) float32 unit vectors; the same for the same seed and number."""
        rng = np.random.default_rng([self.seed, number])
        gap = (1 - self.rho) * np.exp(self.spread * rng.standard_normal(-(-rows // STREET)))
        rhos = np.clip(1 - gap, 0.0, 0.999)
        along = _streets(rng.standard_normal((rows, len(self.scales)), dtype=np.float32), rhos)
        out = self.mean + (along * self.scales) @ self.components
        out += _streets(rng.standard_normal((rows, self.dim), dtype=np.float32), rhos) * self.residual_sigma
        return self.normalised(out)

    def normalised(self, rows: np.ndarray) -> np.ndarray:
        """`rows` (n, dim) with each part L2-normalised, in place."""
        slices = rows.reshape(len(rows), self.parts, -1)
        slices /= np.linalg.norm(slices, axis=2, keepdims=True)
        return rows

    def rows(self, count: int, chunk_rows: int = CHUNK_ROWS):
        """`count` rows, chunk by chunk."""
        for number, start in enumerate(range(0, count, chunk_rows)):
            yield self.chunk(number, min(chunk_rows, count - start))


def fitted_generator(rows, cache: Path, rank: int = 128) -> tuple[DistractorGenerator, np.ndarray]:
    """The generator the scale benchmarks use, fitted on every scale's descriptor before any projection
    ((N, S·D) rows, each scale normalised on its own) of the training cities' crops and queries, with its
    streets fitted to the crops; and those crops' rows, (N, S, D). `rows` is bench_projection.Unprojected."""
    training = training_cities(cache / "training", FIT_SEEDS, pano_height=FIT_PANO_HEIGHT)
    fit = rows.many([r.path for r in training.gallery + training.queries])
    flat = fit.reshape(len(fit), -1)
    crops = len(training.gallery)
    generator = DistractorGenerator.fit(flat, rank, gallery=flat[:crops], parts=fit.shape[1])
    return generator, fit[:crops]


def match_distance(rows, cache: Path, radius_m: float = 25.0) -> float:
    """The median served distance from each of the fit's query photos to its nearest crop within `radius_m`
    (its place): how far a real query lies from its match, which near_copies imitates."""
    training = training_cities(cache / "training", FIT_SEEDS, pano_height=FIT_PANO_HEIGHT)
    crops = combine_scales(rows.many([r.path for r in training.gallery]))
    queries = combine_scales(rows.many([r.path for r in training.queries]))
    lat = np.array([r.lat for r in training.gallery])
    lng = np.array([r.lng for r in training.gallery])
    nearest = []
    for query, record in zip(queries, training.queries):
        near = haversine_m(record.lat, record.lng, lat, lng) <= radius_m
        if near.any():
            nearest.append(float((2 - 2 * crops[near] @ query).min()))
    return float(np.median(nearest))


COPY_NOISE_CHUNK = 1 << 30  # the chunk number near_copies draws its noise from: never a city's


def near_copies(generator: DistractorGenerator, rows: np.ndarray, distance: float) -> np.ndarray:
    """Queries of indexed places: `rows` ((n, dim), a generator's) plus noise shaped like the rows' own
    spread (other rows of the generator, centred), so that, like a real photo's change from its match, it
    lies along the directions the descriptors vary in (isotropic noise would be blown up by a whitening
    projection); scaled by bisection so that the median served distance to the row copied is `distance`."""
    noise = generator.chunk(COPY_NOISE_CHUNK, len(rows))
    noise -= noise.mean(0)

    def copies(sigma: float) -> np.ndarray:
        return generator.normalised(rows + sigma * noise)

    source = generator.served(rows)

    def median_distance(sigma: float) -> float:
        return float(np.median(((generator.served(copies(sigma)) - source) ** 2).sum(1)))

    low, high = 0.0, 1.0
    while median_distance(high) < distance and high < 1e3:
        low, high = high, 2 * high
    for _ in range(30):
        sigma = (low + high) / 2
        low, high = (sigma, high) if median_distance(sigma) < distance else (low, sigma)
    return copies((low + high) / 2)


def _streets(fresh: np.ndarray, rhos: np.ndarray) -> np.ndarray:
    """Standard normal rows → AR(1) walks of STREET rows each, street s stepping with rhos[s] (still standard
    normal row by row); stepped for every street at once, STREET steps in all."""
    count, dim = fresh.shape
    streets = -(-count // STREET)
    out = np.zeros((streets * STREET, dim), fresh.dtype)
    out[:count] = fresh
    walks = out.reshape(streets, STREET, dim)
    rho = rhos[:streets, None].astype(np.float32)
    keep = np.sqrt(1 - rho * rho)
    for t in range(1, STREET):
        walks[:, t] = rho * walks[:, t - 1] + keep * walks[:, t]
    return out[:count]


def nearest_distances(rows: np.ndarray) -> np.ndarray:
    """Each row's squared L2 distance to its nearest other row."""
    gram = rows @ rows.T
    np.fill_diagonal(gram, -np.inf)
    return 2 - 2 * gram.max(1)


SPREADS = (0.0, 0.5, 1.0, 1.5, 2.0, 2.5)


def _fit_streets(generator: DistractorGenerator, real: np.ndarray, steps: int = 16) -> DistractorGenerator:
    """For each spread in SPREADS, the median ρ whose generated rows' median nearest-neighbour distance
    (in the served space) matches `real`'s (served rows) (bisection: it falls as ρ rises); of those, the one whose 10th and 90th percentiles
    come nearest to `real`'s, in log distance."""
    target = np.log(np.percentile(nearest_distances(real), (10, 50, 90)))
    best, best_error = generator, np.inf
    for spread in SPREADS:
        low, high = 0.0, 0.999
        for _ in range(steps):
            rho = (low + high) / 2
            made = np.log(
                np.median(nearest_distances(generator.served(generator.with_streets(rho, spread).chunk(0, len(real)))))
            )
            low, high = (rho, high) if made > target[1] else (low, rho)
        candidate = generator.with_streets((low + high) / 2, spread)
        made = np.log(np.percentile(nearest_distances(candidate.served(candidate.chunk(0, len(real)))), (10, 50, 90)))
        error = float(((made - target) ** 2).sum())
        if error < best_error:
            best, best_error = candidate, error
    return best
