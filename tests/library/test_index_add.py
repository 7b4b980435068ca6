"""vpr.gallery.index.add_rows: IVF-PQ rows coded outside faiss's add land as faiss's own add puts them."""

import faiss
import numpy as np
import pytest

from vpr.gallery.index import add_rows, fill_index


def _trained(dim: int, by_residual: bool, seed: int = 0) -> tuple[faiss.IndexIVFPQ, np.ndarray]:
    rows = np.random.default_rng(seed).standard_normal((6000, dim)).astype(np.float32)
    rows /= np.linalg.norm(rows, axis=1, keepdims=True)
    index = faiss.IndexIVFPQ(faiss.IndexFlatL2(dim), dim, 16, {96: 16, 64: 4, 32: 16}[dim], 8)
    index.by_residual = by_residual
    index.cp.niter = index.pq.cp.niter = 4
    index.train(rows[:4000])
    return index, rows


def _lists(index: faiss.IndexIVF) -> list[tuple[np.ndarray, np.ndarray]]:
    out = []
    for number in range(index.nlist):
        size = index.invlists.list_size(number)
        ids = faiss.rev_swig_ptr(index.invlists.get_ids(number), size).copy()
        codes = faiss.rev_swig_ptr(index.invlists.get_codes(number), size * index.code_size).copy()
        out.append((ids, codes.reshape(size, index.code_size)))
    return out


def _same_but_ties(ours: faiss.IndexIVFPQ, theirs: faiss.IndexIVFPQ, rows: np.ndarray) -> None:
    """Each list holds the same ids in the same order; a PQ code that differs is a tie to float rounding."""
    centroids = faiss.vector_to_array(ours.pq.centroids).reshape(ours.pq.M, ours.pq.ksub, ours.pq.dsub)
    differing = 0
    for number, ((ids, codes), (their_ids, their_codes)) in enumerate(zip(_lists(ours), _lists(theirs))):
        np.testing.assert_array_equal(ids, their_ids)
        for row, sub in zip(*np.nonzero(codes != their_codes)):
            coded = rows[ids[row]] - (ours.quantizer.reconstruct(number) if ours.by_residual else 0)
            piece = coded[sub * ours.pq.dsub : (sub + 1) * ours.pq.dsub]
            distances = [((centroids[sub, c[row, sub]] - piece) ** 2).sum() for c in (codes, their_codes)]
            assert distances[0] == pytest.approx(distances[1], rel=1e-5, abs=1e-7)
            differing += 1
    assert differing <= 1e-4 * len(rows) * ours.pq.M


@pytest.mark.parametrize("by_residual", [True, False])
def test_rows_coded_here_land_as_faiss_adds_them(by_residual):
    ours, rows = _trained(96, by_residual)  # 16 sub-quantisers of 6 dimensions: coded here
    theirs = faiss.clone_index(ours)
    add_rows(ours, rows[:2500])
    add_rows(ours, rows[2500:4000], np.arange(5000, 6500))  # numbered, as a carried index adds its rows
    theirs.add(rows[:2500])
    theirs.add_with_ids(rows[2500:4000], np.arange(5000, 6500))
    assert ours.ntotal == theirs.ntotal == 4000
    numbered = np.concatenate([rows[:2500], np.zeros((2500, 96), np.float32), rows[2500:4000]])
    _same_but_ties(ours, theirs, numbered)
    queries = rows[4000:4050]
    ours.nprobe = theirs.nprobe = 4
    np.testing.assert_array_equal(ours.search(queries, 5)[1], theirs.search(queries, 5)[1])


@pytest.mark.parametrize("dim", [64, 32])  # 4 sub-quantisers of 16 dimensions, 16 of 2: faiss's own way
def test_sub_quantisers_faiss_codes_well_are_left_to_it(dim):
    ours, rows = _trained(dim, True)
    theirs = faiss.clone_index(ours)
    add_rows(ours, rows[:3000])
    theirs.add(rows[:3000])
    for (ids, codes), (their_ids, their_codes) in zip(_lists(ours), _lists(theirs)):
        np.testing.assert_array_equal(ids, their_ids)
        np.testing.assert_array_equal(codes, their_codes)


def test_a_filled_index_finds_its_rows():
    rows = np.random.default_rng(1).standard_normal((4000, 141)).astype(np.float32)
    rows /= np.linalg.norm(rows, axis=1, keepdims=True)
    chunks = (rows[start : start + 1500] for start in range(0, len(rows), 1500))
    index = fill_index("ivf-pq", len(rows), 141, lambda n: rows[:n], chunks)  # 47 sub-quantisers of 3 dims
    assert (index.pq.M, index.pq.dsub, index.ntotal) == (47, 3, len(rows))
    index.nprobe = index.nlist
    _, found = index.search(rows[:200], 1)
    assert np.mean(found[:, 0] == np.arange(200)) >= 0.9
