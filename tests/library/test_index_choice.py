"""A city's index follows its size unless the builder names one, and every distance a search returns is
exact, IVF-PQ included (re-scored from the stored vectors), so cities of any index type merge correctly."""

from __future__ import annotations

import faiss
import numpy as np
import pytest

from tests.library.test_store_segments import MODEL, item_columns, unit_rows
from vpr.gallery import index
from vpr.gallery.index import MAX_RESCORED, RESCORE_BY_PRECISION, exact_distances, index_type_for, rescored_count
from vpr.gallery.store import GalleryStore
from vpr.search import SearchOptions, merge_hits, search_city

DIM = 32


def clustered_rows(rng: np.random.Generator, count: int) -> np.ndarray:
    """Unit vectors around 200 centres: a structure PQ compresses, unlike uniform noise."""
    centres = unit_rows(rng, 200, DIM)
    rows = centres[rng.integers(0, 200, count)] + 0.25 * rng.standard_normal((count, DIM)).astype(np.float32)
    return rows / np.linalg.norm(rows, axis=1, keepdims=True)


def test_auto_is_exact_below_the_threshold_and_ivf_pq_from_it_and_a_named_type_wins(tmp_path):
    rng = np.random.default_rng(1)
    store = GalleryStore(tmp_path, approximate_from=12_000)
    store.publish("turin", item_columns(0, 11_000), clustered_rows(rng, 11_000), MODEL, "auto")
    assert store.manifest("turin")["index_type"] == "flat"
    store.revise("turin", item_columns(11_000, 2_000), clustered_rows(rng, 2_000))  # "auto" is remembered
    assert store.manifest("turin")["index_type"] == "ivf-pq" and store.manifest("turin")["count"] == 13_000
    store.publish("milan", item_columns(0, 13_000, "milan"), clustered_rows(rng, 13_000), MODEL, "flat")
    assert store.manifest("milan")["index_type"] == "flat"
    assert index_type_for("auto", 10**7) == "ivf-pq" and index_type_for("hnsw", 10) == "hnsw"
    with pytest.raises(Exception, match="allowed: flat, ivf-flat, ivf-pq, hnsw, auto"):
        index_type_for("annoy", 10)


def test_ivf_pq_hits_carry_exact_distances_and_merge_with_a_flat_city(tmp_path):
    rng = np.random.default_rng(2)
    store = GalleryStore(tmp_path)
    pq_rows, flat_rows = clustered_rows(rng, 12_000), clustered_rows(rng, 3_000)
    store.publish("turin", item_columns(0, 12_000), pq_rows, MODEL, "ivf-pq")
    store.publish("milan", item_columns(0, 3_000, "milan"), flat_rows, MODEL, "flat")
    turin, milan = store.open("turin"), store.open("milan")
    queries = pq_rows[rng.choice(12_000, 40, replace=False)] + 0.05 * rng.standard_normal((40, DIM)).astype(np.float32)
    queries /= np.linalg.norm(queries, axis=1, keepdims=True)

    found = turin.search(queries, 10, MODEL, precision=3)
    truth = ((pq_rows[None, :, :] - queries[:, None, :]) ** 2).sum(axis=2)
    for q, row in enumerate(found):
        distances = [d for d, _ in row]
        assert distances == sorted(distances)
        np.testing.assert_allclose(distances, truth[q, [p for _, p in row]], rtol=1e-4, atol=1e-5)
    # re-scoring RESCORE_BY_PRECISION[p]·k candidates finds at least as many true neighbours as the codes alone
    exact_top = np.argsort(truth, axis=1)[:, :10]
    _, raw = turin.index.search(queries, 10)
    recall = np.mean([len(set(exact_top[q]) & {p for _, p in row}) / 10 for q, row in enumerate(found)])
    raw_recall = np.mean([len(set(exact_top[q]) & set(raw[q])) / 10 for q in range(40)])
    assert recall >= raw_recall and recall > 0.5

    # one query of each city: merged by distance, the city's own item comes first whatever its index
    options = SearchOptions(k=5, precision=3)
    both = np.stack([pq_rows[7], flat_rows[11]])
    per_city = [search_city(g, both, MODEL, options) for g in (turin, milan)]
    merged = [merge_hits([city[q] for city in per_city], 5, False) for q in range(2)]
    assert (merged[0][0].gallery.city, merged[0][0].position) == ("turin", 7) and merged[0][0].distance < 1e-5
    assert (merged[1][0].gallery.city, merged[1][0].position) == ("milan", 11) and merged[1][0].distance < 1e-5


def test_re_scoring_grows_with_k_and_precision_up_to_a_cap_and_never_below_k():
    assert rescored_count(10, 0, 10**6) == 10 * RESCORE_BY_PRECISION[0]
    assert [rescored_count(10, p, 10**6) for p in range(6)] == sorted(rescored_count(10, p, 10**6) for p in range(6))
    # a shard asked for the most hits (re-ranking, voting) re-scores at most MAX_RESCORED, not k times the factor
    assert rescored_count(100, 5, 10**6) == MAX_RESCORED < 100 * RESCORE_BY_PRECISION[5]
    assert rescored_count(MAX_RESCORED + 5, 5, 10**6) == MAX_RESCORED + 5
    assert rescored_count(10, 5, 300) == 300  # a filter that leaves few rows


def test_re_scoring_gathers_across_segments_and_pads_missing_candidates_with_infinity(tmp_path, monkeypatch):
    rng = np.random.default_rng(4)
    store = GalleryStore(tmp_path, segment_rows=700)  # 3,000 rows in five segments, one with removed rows
    rows = unit_rows(rng, 3_000, DIM)
    store.publish("turin", item_columns(0, 3_000), rows, MODEL, "flat")
    store.remove("turin", ["p5_0", "p1500_0"])
    gallery = store.open("turin")
    live = np.delete(rows, [5, 1500], axis=0)
    assert len(gallery.segments.blocks) > 1
    queries = unit_rows(rng, 3, DIM)
    positions = rng.integers(0, len(live), (3, 9))
    positions[1, 6:] = -1  # fewer candidates than asked, as a small circle leaves
    distances = exact_distances(queries, positions, gallery.descriptors)
    truth = ((live[positions.clip(0)] - queries[:, None, :]) ** 2).sum(axis=2)
    np.testing.assert_allclose(distances[positions >= 0], truth[positions >= 0], rtol=1e-4, atol=1e-5)
    assert np.isinf(distances[positions < 0]).all() and distances.dtype == np.float32
    np.testing.assert_array_equal(gallery.descriptors(positions[0][::-1]), live[positions[0][::-1]])
    monkeypatch.setattr(index, "GATHER_ROWS", 10)  # one query's candidates a gather: the same distances
    np.testing.assert_array_equal(exact_distances(queries, positions, gallery.descriptors), distances)


@pytest.mark.parametrize(
    "dim, code_bytes, subquantisers", [(768, 128, 128), (1280, 128, 128), (96, 128, 96), (40, 16, 10)]
)
def test_an_ivf_pq_code_takes_the_most_sub_quantisers_that_divide_the_dimension(dim, code_bytes, subquantisers):
    built = index.new_index("ivf-pq", 10**6, dim, pq_bytes=code_bytes)
    assert built.pq.M == subquantisers and built.pq.nbits == 8 and built.code_size == subquantisers
    assert index.new_index("ivf-pq", 10**6, 768).pq.M == index.PQ_BYTES


def test_filling_an_index_says_how_far_along_it_is(caplog):
    rows = unit_rows(np.random.default_rng(0), 3000, 16)
    with caplog.at_level("INFO", logger="vpr.gallery.index"):
        built = index.fill_index("ivf-flat", len(rows), 16, lambda n: rows[:n], np.array_split(rows, 30))
    assert built.ntotal == len(rows)
    said = [record.getMessage() for record in caplog.records]
    assert said[0] == "ivf-flat index of 3000 rows: training on 3000 of them"
    filled = [line for line in said if " rows in, " in line]
    assert len(filled) == 10 and filled[-1].startswith("ivf-flat index: 3000 of 3000 rows in")


def test_ivf_pq_codes_of_the_rows_themselves_hold_no_per_list_table():
    """Residual codes make faiss precompute lists × 2^8 × sub-quantisers floats (1.66 GB at 10^7 crops,
    held twice while a hot swap has both versions open); codes of the rows themselves need none."""
    rows = unit_rows(np.random.default_rng(1), 4000, 32)
    built = {}
    for residual in (True, False):
        made = index.new_index("ivf-pq", len(rows), 32, pq_bytes=8, pq_residual=residual)
        made.train(rows)
        made.add(rows)
        made.nprobe = made.nlist
        built[residual] = made
    assert built[True].by_residual and not built[False].by_residual
    assert built[True].precomputed_table.size() > 0 and built[False].precomputed_table.size() == 0
    exact = faiss.knn(rows[:50], rows, 1)[1][:, 0]
    candidates = built[False].search(rows[:50], 20)[1]  # the codes' order, before any exact re-scoring
    assert np.mean([e in c for e, c in zip(exact, candidates)]) >= 0.9
