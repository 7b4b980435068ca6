"""faiss indexes for one city: exact by default, IVF-Flat / IVF-PQ / HNSW for large cities.

Exact search runs over the store's memory-mapped descriptor segments (ExactSegments), with no
index of its own; the approximate types are faiss indexes trained on a sample and filled chunk by chunk.

Distances are squared L2 between L2-normalised descriptors (0 = identical, 4 = opposite),
comparable across cities because nothing here is fitted on a city's descriptors except
the coarse quantiser / PQ codebooks of the approximate types.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Iterable

import faiss
import numpy as np

from vpr.errors import InputError

log = logging.getLogger(__name__)

INDEX_TYPES = ("flat", "ivf-flat", "ivf-pq", "hnsw")
AUTO = "auto"  # a builder's choice meaning: by the city's size (index_type_for)
# From this many crops a city is searched through IVF-PQ, below it exactly (GalleryStore's approximate_from).
# README "Benchmarks" (bench_scale, bench_gateway) has the measurements that set it: at 10^5 crops exact
# search costs several times the most accurate preset, which finds every exact neighbour there.
APPROXIMATE_FROM = 100_000
# precision 0 (fastest) .. 5 (most accurate). IVF-PQ distances are of the compressed codes: fetch
# RESCORE_BY_PRECISION[p]·k candidates, re-score them exactly, keep k. Both tuples were read off
# bench/bench_quantiser.py's grid at 10^6 crops of the compact space (the README has it). With 128-byte
# codes the lists probed, not the codes' ranking, lose most neighbours, so the presets step the lists and
# re-score only what the lists they probe need. Recall at a fixed nprobe falls with the city's size (the
# lists shrink against the neighbourhoods): 256 lists, enough at 10^6, missed 10^7's goal for preset 0 in
# bench/bench_scale.py --country, where 384 kept it, so preset 0 probes 384 and preset 1 sits between.
NPROBE_BY_PRECISION = (384, 512, 512, 768, 1024, 2048)
RESCORE_BY_PRECISION = (32, 32, 64, 64, 64, 128)
# a search for many hits (re-ranking, voting: k up to 100) re-scores at most this many candidates, which
# bounds the rows a search gathers (5,120 × 768-d float32 is 15 MB)
MAX_RESCORED = 5120
# the re-scoring gathers at most this many candidate rows at once, query block by query block
GATHER_ROWS = 8192
EF_SEARCH_BY_PRECISION = (16, 32, 64, 128, 256, 512)
# bytes of an IVF-PQ code (8-bit sub-quantisers, as many as divide the dimension, at most this many):
# 6 dimensions a sub-quantiser of the compact model's 768. With 64 bytes (12 dimensions each) the codes'
# ranking lost neighbours that only re-scoring many times k found again (bench/bench_quantiser.py --codes
# pq64,pq96,pq128 at 10^6)
PQ_BYTES = 128
# codes of each row's residual from its list's centroid: the presets were chosen, and the 10^7 point
# measured, with them. Codes of the rows themselves need no per-list table (bench/bench_quantiser.py pqx<B>).
PQ_RESIDUAL = True
# A revision keeps its parent's IVF index, trained lists and codebooks and the codes of the rows it carries
# over, while the rows added and removed since the index was trained are at most this share of the rows it
# was trained on; past that the index is trained afresh. Training and coding every row again take most of
# an hour at 10^7 rows (bench/bench_store.py --index-type ivf-pq has both ways of a 1 % revision).
RETRAIN_AFTER = 0.25
TRAINING_POINTS_PER_LIST = 64
MIN_TRAINING_ROWS = 10_000  # PQ codebooks of 256 centroids want ≥ 39 points each
SCAN_ROWS = 1 << 16  # rows per faiss.knn call in an exact scan: bounds the gathered copy of a filtered scan


def check_index_type(index_type: str) -> str:
    if index_type not in (*INDEX_TYPES, AUTO):
        allowed = ", ".join((*INDEX_TYPES, AUTO))
        raise InputError(f"unknown index type {index_type!r}; allowed: {allowed}", field="index_type")
    return index_type


def index_type_for(choice: str, count: int, approximate_from: int = APPROXIMATE_FROM) -> str:
    """The index a city of `count` crops gets: the builder's named type, or with AUTO exact search up to
    `approximate_from` crops and IVF-PQ from there (exact search is linear in the city)."""
    check_index_type(choice)
    if choice != AUTO:
        return choice
    return "ivf-pq" if count >= approximate_from else "flat"


def exact_distances(queries: np.ndarray, positions: np.ndarray, descriptors) -> np.ndarray:
    """Squared L2 between each query and its candidates' stored descriptors (-1 positions give inf);
    `descriptors(positions)` reads them from the store."""
    found = positions >= 0
    if not found.any():
        return np.full(positions.shape, np.inf, np.float32)
    block = max(1, GATHER_ROWS // max(1, positions.shape[1]))
    out = np.empty(positions.shape, np.float32)
    for start in range(0, len(queries), block):
        chosen = slice(start, start + block)
        out[chosen] = _gathered_distances(queries[chosen], positions[chosen], found[chosen], descriptors)
    return out


def _gathered_distances(queries: np.ndarray, positions: np.ndarray, found: np.ndarray, descriptors) -> np.ndarray:
    # the -1 padding reads row 0 and is masked below: one (Q, m, D) gather, with no per-query ragged copy
    rows = np.asarray(descriptors(np.where(found, positions, 0).ravel()), np.float32)
    rows = rows.reshape(*positions.shape, queries.shape[1])
    # |r|² + |q|² − 2 r·q, as faiss computes L2 (so these agree with exact search to float rounding); a
    # batched matrix-vector product reads the candidates once, without repeating each query per candidate
    dot = np.matmul(rows, queries[:, :, None])[..., 0]
    norms = np.einsum("qmd,qmd->qm", rows, rows) + np.einsum("qd,qd->q", queries, queries)[:, None]
    return np.where(found, np.maximum(norms - 2 * dot, 0), np.inf).astype(np.float32)


def new_index(
    index_type: str, count: int, dim: int, pq_bytes: int = PQ_BYTES, pq_residual: bool = PQ_RESIDUAL
) -> faiss.Index:
    """An empty faiss index of `index_type` sized for `count` rows (not yet trained); an IVF-PQ code has
    the most sub-quantisers up to `pq_bytes` that divide `dim`, and codes each row's residual from its
    list's centroid when `pq_residual`, else the row itself."""
    check_index_type(index_type)
    if index_type == "flat":
        return faiss.IndexFlatL2(dim)
    if index_type == "hnsw":
        index = faiss.IndexHNSWFlat(dim, 32)
        index.hnsw.efConstruction = 80
        return index
    # ~4·sqrt(N) lists, with at least 39 training points per list as faiss recommends.
    nlist = max(1, min(int(4 * math.sqrt(count)), count // 39))
    quantizer = faiss.IndexFlatL2(dim)
    if index_type == "ivf-flat":
        return faiss.IndexIVFFlat(quantizer, dim, nlist)
    sub = next(m for m in range(min(pq_bytes, dim), 0, -1) if dim % m == 0)
    # PQ codebooks are k-means with 2^nbits centroids: keep ≥ 39 training points per centroid.
    nbits = max(1, min(8, int(math.log2(max(2, count // 39)))))
    index = faiss.IndexIVFPQ(quantizer, dim, nlist, sub, nbits)
    index.by_residual = pq_residual
    return index


def training_rows(index: faiss.Index, count: int) -> int:
    """How many rows to train `index` on: a sample, since k-means gains little past a few dozen points
    per centroid and the sample must fit in memory while the city need not."""
    if index.is_trained:
        return 0
    ivf = _ivf(index)
    return min(count, max(TRAINING_POINTS_PER_LIST * ivf.nlist, MIN_TRAINING_ROWS))


def fill_index(
    index_type: str, count: int, dim: int, sample: Callable[[int], np.ndarray], chunks: Iterable[np.ndarray]
) -> faiss.Index:
    """An index of `index_type` over `count` rows: trained on `sample(n)` (n rows drawn from them),
    then filled chunk by chunk, so that only one chunk is in memory besides the index itself."""
    index = new_index(index_type, count, dim)
    wanted = training_rows(index, count)
    began = time.monotonic()
    if wanted:
        # k-means over the sample and the filling both take most of an hour at 10^7 rows: say how far along
        log.info("%s index of %d rows: training on %d of them", index_type, count, wanted)
        index.train(np.ascontiguousarray(sample(wanted), dtype=np.float32))
    tenth = 0
    for chunk in chunks:
        if len(chunk):
            add_rows(index, chunk)
        if 10 * index.ntotal >= (tenth + 1) * count:
            tenth = 10 * index.ntotal // count
            log.info("%s index: %d of %d rows in, %.0f s", index_type, index.ntotal, count, time.monotonic() - began)
    return index


def add_rows(index: faiss.Index, rows: np.ndarray, ids: np.ndarray | None = None) -> None:
    """`rows` into `index`, numbered `ids` (default: after the last row). IVF-PQ codes of 3 to 15 dimensions
    a sub-quantiser are computed here: faiss codes those one row at a time (ProductQuantizer::compute_codes),
    and its nearest-centroid search by sub-quantiser through BLAS gives the same codes but for exact ties
    (tests/library/test_index_add.py), faster at 6 and 10 dimensions and slower at 2 (bench/bench_index_add.py).
    From 16 faiss itself goes through BLAS."""
    rows = np.ascontiguousarray(rows, dtype=np.float32)
    ids = None if ids is None else np.ascontiguousarray(ids, dtype=np.int64)
    # an IndexIVFPQ itself is what new_index and read_index give
    if not isinstance(index, faiss.IndexIVFPQ) or not 3 <= index.pq.dsub < 16:
        index.add(rows) if ids is None else index.add_with_ids(rows, ids)
        return
    _, lists = index.quantizer.search(rows, 1)
    lists = np.ascontiguousarray(lists[:, 0])
    coded = rows
    if index.by_residual:
        coded = np.empty_like(rows)
        index.quantizer.compute_residual_n(
            len(rows), faiss.swig_ptr(rows), faiss.swig_ptr(coded), faiss.swig_ptr(lists)
        )
    pq, list_bytes = index.pq, index.coarse_code_size()
    codes = np.empty((len(rows), list_bytes + pq.code_size), np.uint8)
    # an IVF code is the list number's low bytes (little-endian), then the row's PQ code
    codes[:, :list_bytes] = lists.astype("<i8").view(np.uint8).reshape(-1, 8)[:, :list_bytes]
    pq_codes = np.empty((len(rows), pq.code_size), np.uint8)
    pq.assign_index = faiss.IndexFlatL2(pq.dsub)
    try:
        pq.compute_codes_with_assign_index(faiss.swig_ptr(coded), faiss.swig_ptr(pq_codes), len(rows))
    finally:
        pq.assign_index = None
    codes[:, list_bytes:] = pq_codes
    index.add_sa_codes(codes, ids)


def carried_index(
    index: faiss.Index, new_ids: np.ndarray, count: int, rows: Callable[[np.ndarray], np.ndarray]
) -> faiss.Index:
    """`index` (an IVF index read into memory) renumbered in place for a new version of `count` rows: row i
    becomes row new_ids[i], or is dropped where that is -1, and the rows no old one became are coded into it
    from `rows(positions)`. faiss removes ids but cannot renumber them, and a version's positions shift
    whenever rows before them go, so each inverted list is rewritten here with its codes as they are."""
    ivf = faiss.extract_index_ivf(index)
    if ivf.direct_map.type != faiss.DirectMap.NoMap:
        raise ValueError("an IVF index with a direct map cannot be renumbered")
    lists, kept = ivf.invlists, 0
    for number in range(ivf.nlist):
        size = lists.list_size(number)
        if not size:
            continue
        ids = new_ids[faiss.rev_swig_ptr(lists.get_ids(number), size)]
        codes = faiss.rev_swig_ptr(lists.get_codes(number), size * lists.code_size).reshape(size, lists.code_size)
        alive = ids >= 0
        ids, codes = np.ascontiguousarray(ids[alive]), np.ascontiguousarray(codes[alive])
        lists.resize(number, len(ids))
        if len(ids):
            lists.update_entries(number, 0, len(ids), faiss.swig_ptr(ids), faiss.swig_ptr(codes))
        kept += len(ids)
    ivf.ntotal = index.ntotal = kept
    added = np.setdiff1d(np.arange(count), new_ids[new_ids >= 0])
    for start in range(0, len(added), GATHER_ROWS):
        chosen = added[start : start + GATHER_ROWS]
        add_rows(index, rows(chosen), chosen)
    return index


class ExactSegments:
    """Exact (flat) search straight over memory-mapped descriptor blocks, without an index copy.

    faiss.knn scans each block (BLAS, as IndexFlatL2 does) and faiss.ResultHeap keeps the top k; the
    blocks stay file-backed pages that every version sharing them (and the page cache) share, so a
    process holding two versions during a hot swap pays for the vectors once. Removed rows are never
    returned: a block with r removed rows is asked for k + r neighbours, and those rows dropped.
    """

    def __init__(self, blocks: list[np.ndarray], offsets: np.ndarray, rows):
        self.blocks = blocks
        self.offsets = offsets
        self.rows = rows  # vpr.gallery.segments.RowMap
        self.d = int(blocks[0].shape[1])

    @property
    def ntotal(self) -> int:
        return self.rows.count

    def search(
        self, queries: np.ndarray, k: int, allowed_ids: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        heap = faiss.ResultHeap(len(queries), k)
        for block, descriptors in enumerate(self.blocks):
            first = int(self.offsets[block])
            if allowed_ids is None:
                for start in range(0, len(descriptors), SCAN_ROWS):
                    end = min(start + SCAN_ROWS, len(descriptors))
                    removed = self.rows.removed_between(first + start, first + end)
                    if end - start > len(removed):
                        self._scan(heap, queries, descriptors[start:end], first + start, k, removed)
            else:
                rows = allowed_ids[(allowed_ids >= first) & (allowed_ids < first + len(descriptors))]
                for start in range(0, len(rows), SCAN_ROWS):
                    chosen = rows[start : start + SCAN_ROWS]
                    distances, found = faiss.knn(queries, np.asarray(descriptors[chosen - first]), min(k, len(chosen)))
                    heap.add_result(distances, chosen[found])
        heap.finalize()
        found = heap.I >= 0
        positions = np.full(heap.I.shape, -1, np.int64)
        positions[found] = self.rows.positions(heap.I[found])
        return heap.D, positions

    @staticmethod
    def _scan(heap, queries, descriptors, first_row: int, k: int, removed: np.ndarray) -> None:
        distances, found = faiss.knn(queries, descriptors, min(len(descriptors), k + len(removed)))
        found += first_row
        if len(removed):
            dead = np.isin(found, removed)
            distances[dead], found[dead] = np.inf, -1
        heap.add_result(distances, found)


def check_precision(precision: int) -> None:
    if not 0 <= precision <= 5:
        raise InputError(
            f"{precision} is not allowed; precision is 0 (fastest) to 5 (most accurate)", field="precision"
        )


def search_params(index: faiss.Index, precision: int, selector: faiss.IDSelector | None):
    check_precision(precision)
    ivf = _ivf(index)
    if ivf is not None:
        return faiss.SearchParametersIVF(sel=selector, nprobe=min(ivf.nlist, NPROBE_BY_PRECISION[precision]))
    if isinstance(index, faiss.IndexHNSW):
        return faiss.SearchParametersHNSW(sel=selector, efSearch=EF_SEARCH_BY_PRECISION[precision])
    return faiss.SearchParameters(sel=selector)


def search_table_bytes(index) -> int | None:
    """Bytes of an IVF-PQ index's precomputed distance table (nlist × sub-quantisers × centroids floats),
    which faiss builds on read and which outweighs the rest of the index in RAM; 0 when it was read
    without, None for an index that never has one (flat, HNSW, IVF-Flat, codes of the rows themselves, or
    a table past faiss's precomputed_table_max_bytes, which faiss then never builds)."""
    ivf = _ivf_pq(index)
    if ivf is None or not ivf.by_residual or ivf.metric_type != faiss.METRIC_L2:
        return None
    if ivf.nlist * ivf.pq.M * ivf.pq.ksub * 4 > faiss.cvar.precomputed_table_max_bytes:
        return None
    return int(ivf.precomputed_table.size()) * 4


def _ivf(index: faiss.Index):
    try:
        return faiss.extract_index_ivf(index)
    except RuntimeError:
        return None


def _ivf_pq(index) -> faiss.IndexIVFPQ | None:
    """The IVF-PQ index inside `index` (a refined or pre-transformed one's too), or None."""
    ivf = None if isinstance(index, ExactSegments) or index is None else _ivf(index)
    ivf = None if ivf is None else faiss.downcast_index(ivf)
    return ivf if isinstance(ivf, faiss.IndexIVFPQ) else None


def rescored_count(k: int, precision: int, available: int) -> int:
    """How many of an IVF-PQ index's candidates a search for `k` re-scores: RESCORE_BY_PRECISION[precision]·k,
    at most MAX_RESCORED unless k itself is more, and never more than the `available` rows."""
    return min(max(k, min(k * RESCORE_BY_PRECISION[precision], MAX_RESCORED)), available)


def search(
    index: faiss.Index,
    queries: np.ndarray,
    k: int,
    precision: int = 5,
    allowed_ids: np.ndarray | None = None,
    descriptors: Callable[[np.ndarray], np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """(distances, positions) each (Q, k'); k' = k capped by the searchable count, -1 padded.

    With `allowed_ids`, faiss only ever visits those items (an ID selector), never the
    whole city followed by a post-filter. With `descriptors` (the stored vectors by position), an IVF-PQ
    index's RESCORE_BY_PRECISION[precision]·k candidates are re-scored exactly: every distance returned is then exact, so
    cities of any index type merge by the same distance.
    """
    queries = np.ascontiguousarray(queries, dtype=np.float32)
    empty = np.zeros((len(queries), 0), np.float32), np.zeros((len(queries), 0), np.int64)
    if isinstance(index, ExactSegments):
        check_precision(precision)
        physical = None if allowed_ids is None else index.rows.physical(np.asarray(allowed_ids, np.int64))
        k = min(k, index.ntotal if allowed_ids is None else len(allowed_ids))
        return index.search(queries, k, physical) if k > 0 else empty
    selector = None
    if allowed_ids is not None:
        allowed_ids = np.ascontiguousarray(allowed_ids, dtype=np.int64)
        if len(allowed_ids) == 0 or index.ntotal == 0:
            return empty
        selector = faiss.IDSelectorBatch(allowed_ids)
    k = min(k, index.ntotal if allowed_ids is None else len(allowed_ids))
    if k <= 0:
        return empty
    params = search_params(index, precision, selector)
    if descriptors is None or _ivf_pq(index) is None:
        return index.search(queries, k, params=params)
    fetched = rescored_count(k, precision, index.ntotal if allowed_ids is None else len(allowed_ids))
    _, positions = index.search(queries, fetched, params=params)
    distances = exact_distances(queries, positions, descriptors)
    order = np.argsort(distances, axis=1, kind="stable")[:, :k]
    positions = np.take_along_axis(positions, order, axis=1)
    distances = np.take_along_axis(distances, order, axis=1)
    positions[~np.isfinite(distances)] = -1
    return distances, positions
