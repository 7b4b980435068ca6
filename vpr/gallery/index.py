"""faiss indexes for one city: exact by default, IVF-Flat / IVF-PQ / HNSW for large cities.

Distances are squared L2 between L2-normalised descriptors (0 = identical, 4 = opposite),
comparable across cities because nothing here is fitted on a city's descriptors except
the coarse quantiser / PQ codebooks of the approximate types.
"""

from __future__ import annotations

import math

import faiss
import numpy as np

from vpr.errors import InputError

INDEX_TYPES = ("flat", "ivf-flat", "ivf-pq", "hnsw")
# precision 0 (fastest) .. 5 (most accurate)
NPROBE_BY_PRECISION = (1, 2, 4, 8, 16, 64)
EF_SEARCH_BY_PRECISION = (16, 32, 64, 128, 256, 512)


def build_index(descriptors: np.ndarray, index_type: str = "flat") -> faiss.Index:
    if index_type not in INDEX_TYPES:
        raise InputError(f"unknown index type {index_type!r}; allowed: {', '.join(INDEX_TYPES)}", field="index_type")
    descriptors = np.ascontiguousarray(descriptors, dtype=np.float32)
    count, dim = descriptors.shape
    if index_type == "flat":
        index = faiss.IndexFlatL2(dim)
    elif index_type == "hnsw":
        index = faiss.IndexHNSWFlat(dim, 32)
        index.hnsw.efConstruction = 80
    else:
        # ~4·sqrt(N) lists, with at least 39 training points per list as faiss recommends.
        nlist = max(1, min(int(4 * math.sqrt(count)), count // 39))
        quantizer = faiss.IndexFlatL2(dim)
        if index_type == "ivf-flat":
            index = faiss.IndexIVFFlat(quantizer, dim, nlist)
        else:
            sub = next(m for m in (64, 32, 16, 8, 4, 2, 1) if dim % m == 0 and m <= dim)
            # PQ codebooks are k-means with 2^nbits centroids: keep ≥ 39 training points per centroid.
            nbits = max(1, min(8, int(math.log2(max(2, count // 39)))))
            index = faiss.IndexIVFPQ(quantizer, dim, nlist, sub, nbits)
        index.train(descriptors)
    if count:
        index.add(descriptors)
    return index


def search_params(index: faiss.Index, precision: int, selector: faiss.IDSelector | None):
    if not 0 <= precision <= 5:
        raise InputError(
            f"{precision} is not allowed; precision is 0 (fastest) to 5 (most accurate)", field="precision"
        )
    ivf = _ivf(index)
    if ivf is not None:
        return faiss.SearchParametersIVF(sel=selector, nprobe=min(ivf.nlist, NPROBE_BY_PRECISION[precision]))
    if isinstance(index, faiss.IndexHNSW):
        return faiss.SearchParametersHNSW(sel=selector, efSearch=EF_SEARCH_BY_PRECISION[precision])
    return faiss.SearchParameters(sel=selector)


def _ivf(index: faiss.Index):
    try:
        return faiss.extract_index_ivf(index)
    except RuntimeError:
        return None


def search(
    index: faiss.Index, queries: np.ndarray, k: int, precision: int = 5, allowed_ids: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """(distances, positions) each (Q, k'); k' = k capped by the searchable count, -1 padded.

    With `allowed_ids`, faiss only ever visits those items (an ID selector), never the
    whole city followed by a post-filter.
    """
    queries = np.ascontiguousarray(queries, dtype=np.float32)
    selector = None
    if allowed_ids is not None:
        allowed_ids = np.ascontiguousarray(allowed_ids, dtype=np.int64)
        if len(allowed_ids) == 0 or index.ntotal == 0:
            return np.zeros((len(queries), 0), np.float32), np.zeros((len(queries), 0), np.int64)
        selector = faiss.IDSelectorBatch(allowed_ids)
    k = min(k, index.ntotal if allowed_ids is None else len(allowed_ids))
    if k <= 0:
        return np.zeros((len(queries), 0), np.float32), np.zeros((len(queries), 0), np.int64)
    distances, positions = index.search(queries, k, params=search_params(index, precision, selector))
    return distances, positions
