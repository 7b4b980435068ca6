"""Sequence search: SeqSLAM-style temporal consistency over a gallery's order.

A query that is an ordered series of frames (a drive, a walk, a video) is matched as a whole: frame t is
scored by the best straight line, in (query frame × gallery place) space, through the window of the last
L frames ending at t. One place per gallery sequence position (a panorama's crops are one place: the
place's distance to a frame is the minimum over its crops). The steps:

1. The difference matrix D[t, p]: squared-L2 descriptor distance of frame t to place p (for tiny frames
   mixed with raw-pixel differences, vpr.pixels).
2. Contrast enhancement (SeqSLAM's normalisation along the gallery axis): each D[t, p] minus the mean
   of D[t, ·] over the places within `contrast_radius` of p (default: the whole row), divided by their
   standard deviation. A frame that is far from everything (night, blur) then still has its relative
   minima, and frames weigh alike in a line. In the full matrix each cell is also standardised along the
   query axis, per place over the frames seen so far, and the two are averaged (`place_contrast`): a hub
   place near every frame loses its pull.
   Re-ranked (rerank with sequence), the rows are first standardised and each frame's verified
   candidates lowered by `verification_weight` × how far their inliers stand above the mean of the
   frame's verified candidates (verification_bonus, verified_rows; past the cap SparseCosts lowers them).
3. Line search: for each end place p and speed v (gallery places per query frame) the line visits
   places p − v·k at frames t − k, k = 0..L'−1 (L' = min(L, t+1): the first L−1 frames use the frames
   seen so far, the online protocol; a drive slower than the gallery gets ⌈L / v̂⌉ frames, v̂ the speed
   memory's, at most L / min_speed: `slow_window`). Its cost is the mean enhanced difference along it
   over the cells that lie on the gallery (a line needs half of them there); past the full-matrix cap, a
   place the index did not return counts MISSING. Speeds are sampled from `min_speed` to `max_speed` so the line's far
   end moves by at most one place between neighbouring speeds; non-unit speeds (0.5× to 2×) are
   followed, not only the diagonal.
4. Speed memory: a line whose speed strays from the median speed of the earlier frames' own best lines
   (`speed_memory` of them, each found without this prior) pays `speed_prior` × (ln v − ln v̂)²:
   neighbouring places look alike, so inside one window the speed is poorly pinned, while a drive's
   speed changes slowly.
5. Each frame's predictions: the end places of its best lines, by sequence score = −cost (higher is
   better; a score of 1 means the line sits one standard deviation below the row's mean).

Two ways to get D. A small gallery (at most `full_matrix_max_places` places) gets the full matrix, every
frame against every place (exact; the contrast sees true neighbours and every place's column). Beyond
that cap only each frame's top `candidates` crops come from the index (faiss, so a 10^7-crop gallery
never materialises a dense row); they are standardised by the frame's candidate distances (from the
farthest candidate, in units of their standard deviation), every other cell is MISSING, and there is no
place contrast. The line search then scores only end places among the current frame's candidates and
the previous frame's best lines carried one frame on. vpr.sequence_gallery applies this to a
GalleryVersion.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from vpr.errors import InputError

DEFAULT_LENGTH = 10  # frames per window: SeqSLAM's usual length
DEFAULT_MIN_SPEED = 0.5  # gallery places per query frame: a query twice as dense as the gallery ...
DEFAULT_MAX_SPEED = 2.0  # ... to half as dense (every second gallery place)
# Places either side in the local normalisation; None: the whole row. SeqSLAM's window (radius 10) was
# made for pixel differences; on CNN descriptors neighbouring places are near-duplicates, the true
# match's valley fills its window, and Gardens Point R@1 at L = 10 fell from 1.000 (whole row) to 0.865
# (radius 10) on day_right → night_right (bench/bench_sequence.py prints both), so the default is the row.
DEFAULT_CONTRAST_RADIUS = None
DEFAULT_CANDIDATES = 100  # crops per frame from the index when the gallery is past the full-matrix cap
# Full matrix up to this many places: the line search costs frames × places × speeds × L lookups, about
# 10^8 at 5,000 places, 100 frames, L = 10 and 15 speeds (19 ms per frame here, bench_sequence_scale.py).
DEFAULT_FULL_MATRIX_MAX_PLACES = 5000
# Place contrast (PlaceContrastCosts) from this many frames seen: fewer give no column statistics. On
# Gardens Point at L = 10, 1×, it took day_left → night_right from 0.825 to 0.955 (bench_sequence.py).
PLACE_CONTRAST_FROM = 5
# Speed memory: a line's cost gains speed_prior × (ln v − ln v̂)², v̂ the median speed of the best lines
# (found without the prior) of the last `speed_memory` frames with a whole window: only earlier frames,
# so still online. Inside one window neighbouring places look alike, so lines a little too slow or too
# fast score nearly as well as the true one and end 3-4 places off; a drive's speed changes slowly, so
# the frames before pin it. Chosen on Gardens Point (bench_sequence.py, all three pairs at 1×, 2× and
# 0.5×): R@1 at L = 10, 1×, is 1.000 / 0.955 / 0.980 with it and 0.980 / 0.830 / 0.925 without. Keeping
# the winners' speeds (prior included) instead locked onto a wrong early speed (0.270 at L = 5, 2×,
# on day_left → night_right), so the memory keeps each window's own. 0 turns it off.
DEFAULT_SPEED_MEMORY = 40
DEFAULT_SPEED_PRIOR = 2.0
# Raw pixels for tiny frames (vpr.pixels): "auto" uses them when every frame is tiny and every gallery
# item has a thumbnail, "on" insists (InputError when the gallery has none), "off" never. The weight of
# the pixel differences in the mix with the descriptor's (each row-standardised): chosen on Gardens
# Point shrunk to 64×32 and 64×36 (bench/bench_sequence_pixels.py, the three pairs at 1×): mean R@1 at
# L = 10 0.957 at 0.25 against 0.885 at 0.5, 0.533 for pixels alone and 0.899 for the descriptor alone.
DEFAULT_PIXELS = "auto"
DEFAULT_PIXEL_WEIGHT = 0.25
# Re-ranked sequences (rerank with sequence): each frame's top candidates are spatially verified as a
# single image's would be (vpr.rerank), and a verified place's enhanced difference drops by this weight ×
# its inliers' standard score among the frame's verified candidates (verification_bonus). One frame's
# verification is often wrong on repetitive structure, so it only tilts the rows; the line search still
# needs the frames around it to agree. Chosen on the rows of bench/bench_sequence.py --rerank and
# bench/bench_sequence_tiny.py --rerank (Gardens Point walks, tiny frames and synthetic drives).
DEFAULT_VERIFICATION_WEIGHT = 1.0
MAX_LENGTH = 100
TRACKED_LINES = 10  # past the cap, each frame's best lines carried on to the next frame's end places
MAX_SPEED = 10.0
MAX_FRAMES = 1000
MISSING = 0.0  # enhanced difference of a place the index did not return: as far as the farthest candidate


@dataclass(frozen=True)
class SequenceOptions:
    """How a sequence is searched; every field is checked, InputError names the bad one."""

    length: int = DEFAULT_LENGTH
    min_speed: float = DEFAULT_MIN_SPEED
    max_speed: float = DEFAULT_MAX_SPEED
    contrast_radius: int | None = DEFAULT_CONTRAST_RADIUS
    candidates: int = DEFAULT_CANDIDATES
    full_matrix_max_places: int = DEFAULT_FULL_MATRIX_MAX_PLACES
    speed_memory: int = DEFAULT_SPEED_MEMORY
    speed_prior: float = DEFAULT_SPEED_PRIOR
    place_contrast: bool = True  # the full matrix only (PlaceContrastCosts)
    # A drive slower than the gallery (remembered speed v̂ < 1 place per frame) gets a window of
    # ceil(length / v̂) frames, at most length / min_speed: L counts gallery places crossed, not frames.
    slow_window: bool = True
    pixels: str = DEFAULT_PIXELS  # raw-pixel differences for tiny frames (vpr.pixels): auto, on, off
    pixel_weight: float = DEFAULT_PIXEL_WEIGHT
    verification_weight: float = DEFAULT_VERIFICATION_WEIGHT  # re-ranked sequences only

    def __post_init__(self):
        _check_int(self.length, "sequence_length", 1, MAX_LENGTH)
        for name, value in (("min_speed", self.min_speed), ("max_speed", self.max_speed)):
            if not (isinstance(value, (int, float)) and math.isfinite(value) and 0 < value <= MAX_SPEED):
                raise InputError(f"{value!r} is not allowed; a speed is > 0 and ≤ {MAX_SPEED:g}", field=name)
        if self.min_speed > self.max_speed:
            raise InputError(f"{self.min_speed:g} is above max_speed {self.max_speed:g}", field="min_speed")
        if self.contrast_radius is not None:
            _check_int(self.contrast_radius, "contrast_radius", 1, 10**6)
        _check_int(self.candidates, "sequence_candidates", 1, 1000)
        _check_int(self.full_matrix_max_places, "full_matrix_max_places", 0, 10**6)
        _check_int(self.speed_memory, "speed_memory", 0, 10**5)
        if not isinstance(self.place_contrast, bool):
            raise InputError(
                f"{self.place_contrast!r} is not allowed; place_contrast is true or false", field="place_contrast"
            )
        if not isinstance(self.slow_window, bool):
            raise InputError(f"{self.slow_window!r} is not allowed; slow_window is true or false", field="slow_window")
        if self.pixels not in ("auto", "on", "off"):
            raise InputError(f"{self.pixels!r} is not allowed; pixels is auto, on or off", field="pixels")
        weight = self.pixel_weight
        if not (isinstance(weight, (int, float)) and not isinstance(weight, bool) and 0 < weight <= 1):
            raise InputError(f"{weight!r} is not allowed; pixel_weight is above 0 and at most 1", field="pixel_weight")
        prior = self.speed_prior
        if not (isinstance(prior, (int, float)) and math.isfinite(prior) and 0 <= prior <= 100):
            raise InputError(f"{prior!r} is not allowed; speed_prior is 0 to 100", field="speed_prior")
        weight = self.verification_weight
        if not (isinstance(weight, (int, float)) and math.isfinite(weight) and 0 <= weight <= 100):
            raise InputError(f"{weight!r} is not allowed; verification_weight is 0 to 100", field="verification_weight")

    @property
    def max_window(self) -> int:
        """The most frames a window spans: `length`, or with `slow_window` length / min_speed (a length
        of 1 stays one frame: a single frame's answer)."""
        if not self.slow_window or self.min_speed >= 1 or self.length == 1:
            return self.length
        return math.ceil(self.length / self.min_speed - 1e-9)

    def window(self, speed_centre: float | None) -> int:
        """Frames in a window given the remembered speed (ln v̂; None: not known yet, `length`)."""
        if speed_centre is None or self.max_window == self.length:
            return self.length
        return int(min(self.max_window, max(self.length, math.ceil(self.length / math.exp(speed_centre) - 1e-6))))

    @property
    def speeds(self) -> np.ndarray:
        """Speeds sampled so that neighbouring lines' far ends (the longest window back) lie ≤ 1 place apart."""
        span = (self.max_speed - self.min_speed) * (self.max_window - 1)
        return np.linspace(self.min_speed, self.max_speed, max(1, math.ceil(span) + 1))


def _check_int(value, field: str, low: int, high: int) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not low <= value <= high:
        raise InputError(f"{value!r} is not allowed; {field} is an integer from {low} to {high}", field=field)


def check_frames(count: int) -> None:
    if not 1 <= count <= MAX_FRAMES:
        raise InputError(f"{count} frames; a sequence holds 1 to {MAX_FRAMES}", field="frames")


def contrast_enhance(differences: np.ndarray, radius: int | None) -> np.ndarray:
    """(frames, places) → the same shape: each cell standardised by the mean and standard deviation of
    its row over the places within `radius` of it (windows shrink at the gallery's ends), or over the
    whole row when `radius` is None. Cumulative sums make it O(frames × places) whatever the radius."""
    d = np.asarray(differences, np.float64)
    frames, places = d.shape
    if places == 0:
        return d.astype(np.float32)
    radius = places if radius is None else radius
    zero = np.zeros((frames, 1))
    s1 = np.concatenate([zero, np.cumsum(d, axis=1)], axis=1)
    s2 = np.concatenate([zero, np.cumsum(d * d, axis=1)], axis=1)
    lo = np.maximum(np.arange(places) - radius, 0)
    hi = np.minimum(np.arange(places) + radius + 1, places)
    n = (hi - lo).astype(np.float64)
    mean = (s1[:, hi] - s1[:, lo]) / n
    var = np.maximum((s2[:, hi] - s2[:, lo]) / n - mean * mean, 0.0)
    # A flat window (identical distances) carries no contrast: its cells become the mean, not ±inf.
    std = np.sqrt(var)
    out = np.where(std > 1e-12, (d - mean) / np.where(std > 1e-12, std, 1.0), 0.0)
    return out.astype(np.float32)


def verification_bonus(inliers) -> np.ndarray:
    """One frame's verified candidates' inliers → how far each stands above their mean, in their standard
    deviations; 0 at or below the mean, and for every candidate when they are alike. Relative, so a frame
    whose candidates all share matches (repetitive structure, night) moves nothing."""
    inliers = np.asarray(inliers, np.float64)
    std = inliers.std() if len(inliers) > 1 else 0.0
    if std < 1e-9:
        return np.zeros(len(inliers))
    return np.maximum((inliers - inliers.mean()) / std, 0.0)


def verified_rows(enhanced: np.ndarray, verified: list, weight: float) -> np.ndarray:
    """The full matrix's enhanced rows with each frame's verified places lowered by weight ×
    verification_bonus. `verified[t]`: (places, inliers) of frame t's verified candidates (a place may
    repeat: its best crop counts), or None for a frame left unverified."""
    out = np.array(enhanced, np.float64)
    for frame, evidence in enumerate(verified):
        if evidence is None or not len(evidence[0]):
            continue
        places = np.asarray(evidence[0], np.int64)
        lowered = out[frame, places] - weight * verification_bonus(evidence[1])
        np.minimum.at(out[frame], places, lowered)
    return out.astype(np.float32)


class DenseCosts:
    """Enhanced differences of every frame against every place (the full matrix). `allowed` (sorted
    places) limits the end places, i.e. the predictions (a search circle); lines still cross the rest."""

    def __init__(self, enhanced: np.ndarray, allowed: np.ndarray | None = None):
        self.enhanced = np.asarray(enhanced, np.float32)
        self.frames, self.places = self.enhanced.shape
        self.allowed = np.arange(self.places) if allowed is None else np.asarray(allowed, np.int64)

    def advance(self, frame: int) -> None:
        """The search has reached `frame` (frames come in order from 0): nothing changes here."""

    def row(self, frame: int) -> np.ndarray:
        return self.enhanced[frame]

    def at(self, frame: int, places: np.ndarray) -> np.ndarray:
        """Enhanced differences at these places (any shape); NaN off the gallery."""
        inside = (places >= 0) & (places < self.places)
        out = np.full(places.shape, np.nan, np.float32)
        out[inside] = self.row(frame)[places[inside]]
        return out

    def ends(self, frame: int, previous: FrameResult | None) -> np.ndarray:
        return self.allowed


class PlaceContrastCosts(DenseCosts):
    """The full matrix with hubs tamed: each cell is the mean of its row-enhanced difference (DenseCosts)
    and the row-enhanced difference after each place's column was standardised over the frames seen so
    far (online: at frame t, frames 0..t; from PLACE_CONTRAST_FROM frames on, before that the row's alone).
    A place near every frame (a hub: bland or dark views pull many night frames) then stands out only
    where it is nearer than usual. Costs L × places per frame: the window's rows are redone as the
    column statistics move."""

    def __init__(self, differences: np.ndarray, radius: int | None, length: int, allowed: np.ndarray | None = None):
        self.differences = np.asarray(differences, np.float64)
        super().__init__(contrast_enhance(self.differences, radius), allowed)
        self.radius, self.length = radius, length
        self._sum = np.zeros(self.places)
        self._squares = np.zeros(self.places)
        self._next = 0
        self._rows: dict[int, np.ndarray] = {}

    def advance(self, frame: int) -> None:
        if frame != self._next:
            raise ValueError(f"frames come in order: expected {self._next}, got {frame}")
        self._next += 1
        d = self.differences[frame]
        self._sum += d
        self._squares += d * d
        first = max(0, frame - self.length + 1)
        if self._next < PLACE_CONTRAST_FROM:
            self._rows = {f: self.enhanced[f] for f in range(first, frame + 1)}
            return
        mean = self._sum / self._next
        std = np.sqrt(np.maximum(self._squares / self._next - mean * mean, 0.0))
        window = self.differences[first : frame + 1]
        by_place = np.where(std > 1e-12, (window - mean) / np.where(std > 1e-12, std, 1.0), 0.0)
        mixed = 0.5 * (self.enhanced[first : frame + 1] + contrast_enhance(by_place, self.radius))
        self._rows = {f: mixed[i] for i, f in enumerate(range(first, frame + 1))}

    def row(self, frame: int) -> np.ndarray:
        return self._rows[frame]


def dense_costs(differences: np.ndarray, options: SequenceOptions, allowed: np.ndarray | None = None) -> DenseCosts:
    """The full matrix's costs under `options`: with or without the place contrast."""
    if options.place_contrast:
        return PlaceContrastCosts(differences, options.contrast_radius, options.max_window, allowed)
    return DenseCosts(contrast_enhance(differences, options.contrast_radius), allowed)


class SparseCosts:
    """Each frame's candidate places only (from the index); every other cell is MISSING.

    `places[t]` and `distances[t]` are frame t's candidates (a place may repeat: its crops; the nearest
    counts). Each frame's distances are measured from its farthest candidate in units of their standard
    deviation, the closest a top-K list comes to SeqSLAM's local normalisation: every candidate is ≤ 0,
    so a place the index did not return (MISSING, 0) never beats one it did."""

    def __init__(
        self,
        places: list[np.ndarray],
        distances: list[np.ndarray],
        total_places: int,
        bonuses: list[np.ndarray | None] | None = None,
        weight: float = 0.0,
    ):
        """`bonuses[t]` (re-ranked sequences): per candidate of frame t, its verification_bonus (0 when
        unverified), or None; a place's enhanced difference drops by `weight` × its crops' largest."""
        self.frames = len(places)
        self.places = total_places
        self._places, self._z = [], []
        for frame, (p, d) in enumerate(zip(places, distances)):
            p = np.asarray(p, np.int64)
            d = np.asarray(d, np.float64)
            order = np.lexsort((d, p))  # by place, nearest crop first
            p, d = p[order], d[order]
            first = np.ones(len(p), bool)
            first[1:] = p[1:] != p[:-1]
            p, d = p[first], d[first]
            std = d.std() if len(d) > 1 else 0.0
            z = (d - d.max()) / std if std > 1e-12 else np.zeros_like(d)
            bonus = None if bonuses is None else bonuses[frame]
            if bonus is not None and len(p):
                z = z - weight * np.maximum.reduceat(np.asarray(bonus, np.float64)[order], np.flatnonzero(first))
            self._places.append(p)
            self._z.append(z.astype(np.float32))

    def at(self, frame: int, places: np.ndarray) -> np.ndarray:
        """Enhanced differences at these places (any shape): MISSING for a place the index did not
        return, NaN off the gallery."""
        known, z = self._places[frame], self._z[frame]
        out = np.where((places >= 0) & (places < self.places), np.float32(MISSING), np.float32(np.nan))
        if not len(known):
            return out
        slot = np.clip(np.searchsorted(known, places), 0, len(known) - 1)
        hit = known[slot] == places
        out[hit] = z[slot[hit]]
        return out

    def advance(self, frame: int) -> None:
        """The search has reached `frame`: nothing changes here (no column statistics past the cap)."""

    def ends(self, frame: int, previous: FrameResult | None) -> np.ndarray:
        """The frame's candidates, plus the previous frame's best lines carried one frame on (at their
        speeds, ±1 place): a place the index missed for this one frame stays reachable while the frames
        before it hold its line up."""
        own = self._places[frame]
        if previous is None or not len(previous.places):
            return own
        top = slice(0, TRACKED_LINES)
        ahead = np.floor(previous.places[top] + previous.speeds[top] + 0.5).astype(np.int64)
        carried = (ahead[:, None] + np.array([-1, 0, 1])[None, :]).ravel()
        carried = carried[(carried >= 0) & (carried < self.places)]
        return np.union1d(own, carried)


@dataclass(frozen=True)
class FrameResult:
    """One frame's best end places, best first, with their sequence scores and the speeds of their lines."""

    places: np.ndarray  # int64
    scores: np.ndarray  # float32, −mean enhanced difference along the line (higher is better)
    speeds: np.ndarray  # float32, gallery places per query frame


class LineCosts(NamedTuple):
    costs: np.ndarray  # per end place, the lowest cost over the speeds (prior included)
    speeds: np.ndarray  # the speed of that line
    window_speed: float | None  # the speed of the window's best line without the prior


def line_costs(
    costs,
    frame: int,
    ends: np.ndarray,
    options: SequenceOptions,
    speed_centre: float | None = None,
    window: int | None = None,
) -> LineCosts:
    """For each end place, the lowest cost over the speeds of a line ending there at `frame`, and that
    line's speed. The window is the `options.length` frames ending at `frame` (fewer at the start); the
    cost is the mean along the line plus, given `speed_centre` (ln of the remembered speed), the speed
    prior."""
    speeds = options.speeds
    back = np.arange(min(window or options.length, frame + 1))
    total = np.zeros((len(ends), len(speeds)), np.float32)
    inside = np.zeros((len(ends), len(speeds)), np.int32)
    for k in back:
        # Place of each (end, speed) line k frames back, the nearest one, halves rounded up (np.rint's
        # halves-to-even would step a 0.5× line unevenly: 8, 8, 8, 9, 10, 10, 10).
        places = np.floor(ends[:, None] - speeds[None, :] * k + 0.5).astype(np.int64)
        cost = costs.at(frame - int(k), places)
        on = ~np.isnan(cost)
        total += np.where(on, cost, 0.0)
        inside += on
    # The mean over the line's cells on the gallery: a query that began before the gallery's first place
    # is still followed. A line needs half its window on the gallery, else one frame could carry it.
    enough = inside >= max(1, math.ceil(len(back) / 2))
    mean = np.where(enough, total / np.maximum(inside, 1), np.inf)
    # The speed of the window's own best line, before any prior: what the memory keeps, so that a wrong
    # early estimate cannot feed itself through the prior.
    own = speeds[np.unravel_index(np.argmin(mean), mean.shape)[1]] if np.isfinite(mean).any() else None
    if speed_centre is not None and options.speed_prior:
        mean = mean + np.float32(options.speed_prior) * ((np.log(speeds) - speed_centre) ** 2)[None, :]
    best = np.argmin(mean, axis=1)
    return LineCosts(mean[np.arange(len(ends)), best], speeds[best].astype(np.float32), own)


def search_frames(costs, k: int, options: SequenceOptions) -> list[FrameResult]:
    """Every frame's top-`k` end places by sequence score (online: frame t sees frames ≤ t only; the
    sparse costs also carry the previous frame's best lines, which saw only earlier frames)."""
    wanted, k = k, max(k, TRACKED_LINES)  # TRACKED_LINES are carried to the next frame; cut to k below
    results: list[FrameResult] = []
    remembered: list[float] = []  # ln speed of each whole-window frame's best line (the speed memory)
    for frame in range(costs.frames):
        costs.advance(frame)
        ends = np.asarray(costs.ends(frame, results[-1] if results else None), np.int64)
        if not len(ends):
            results.append(FrameResult(np.zeros(0, np.int64), np.zeros(0, np.float32), np.zeros(0, np.float32)))
            continue
        recent = remembered[-options.speed_memory :] if options.speed_memory else []
        centre = float(np.median(recent)) if recent else None
        cost, speed, window_speed = line_costs(costs, frame, ends, options, centre, options.window(centre))
        top = np.argsort(cost, kind="stable")[:k]
        top = top[np.isfinite(cost[top])]  # ends with no line on the gallery are no answer
        results.append(FrameResult(ends[top], (-cost[top]).astype(np.float32), speed[top]))
        if window_speed is not None and frame >= options.length - 1:
            remembered.append(float(np.log(window_speed)))
    return [FrameResult(r.places[:wanted], r.scores[:wanted], r.speeds[:wanted]) for r in results]
