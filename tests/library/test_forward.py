"""The two forward engines (vpr.forward): ONNX Runtime gives eager torch's descriptors and block maps, so
a multi-scale search with local features is the same whichever engine runs it."""

import numpy as np
import pytest
import torch

from tests.library.test_rerank import scene
from vpr.embedding import Embedder
from vpr.errors import InputError
from vpr.forward import LOCAL_BLOCK, OnnxForward, TorchForward, build_forward
from vpr.multiscale import DEFAULT_LONG_SIDES
from vpr.rerank import MULTI_SCALE_SETTINGS, LocalFeatureExtractor, mutual_matches


@pytest.fixture(scope="module")
def lite0():
    from vpr.models import load_model

    return load_model()


@pytest.fixture(scope="module")
def onnx(lite0, tmp_path_factory):
    return OnnxForward.from_model(lite0, tmp_path_factory.mktemp("onnx"), threads=1)


def test_onnx_matches_torch_descriptors_and_block_maps(lite0, onnx):
    batch = np.stack([scene(1, 288, 512), scene(2, 288, 512)])
    d_torch, m_torch = TorchForward(lite0)(batch, LOCAL_BLOCK)
    d_onnx, m_onnx = onnx(batch, LOCAL_BLOCK)
    assert d_onnx.shape == d_torch.shape == (2, lite0.descriptor_dim)
    assert (d_onnx * d_torch).sum(1).min() > 0.9999
    assert m_onnx.shape == m_torch.shape == (2, 112, 18, 32)  # block 10: stride 16
    assert torch.allclose(m_onnx, m_torch, atol=1e-3 * float(m_torch.abs().max()))
    assert onnx(batch)[1] is None  # no map asked for: none computed out of the graph
    with pytest.raises(InputError, match="block 10's map, not block 8"):
        onnx(batch, 8)
    with pytest.raises(InputError, match="uint8"):
        onnx(batch.astype(np.float32))


def test_export_is_cached_by_model_and_block(lite0, onnx):
    again = OnnxForward.from_model(lite0, onnx.path.parent, threads=1)
    assert not again.exported and again.path == onnx.path and again.local_block == LOCAL_BLOCK
    with pytest.raises(InputError, match="allowed: torch, onnxruntime"):
        build_forward("tensorrt", lite0)


def test_multi_scale_search_with_local_features_is_engine_independent(lite0, onnx):
    images = [scene(3), scene(4, 240, 320)]
    results = []
    for forward in (TorchForward(lite0), onnx):
        embedder = Embedder(lite0, DEFAULT_LONG_SIDES, forward)
        extractor = LocalFeatureExtractor(embedder, MULTI_SCALE_SETTINGS)
        assert extractor.shares_global_pass
        descriptors, local = extractor.embed_with_local_features(images)
        np.testing.assert_allclose(descriptors, embedder.embed_pixels(images), atol=1e-5)
        results.append((descriptors, local))
    (d_torch, l_torch), (d_onnx, l_onnx) = results
    assert (d_torch * d_onnx).sum(1).min() > 0.9999
    for a, b in zip(l_torch, l_onnx):
        for x, y in zip((a, *a.levels), (b, *b.levels)):
            assert x.grid == y.grid and np.abs(x.descriptors.astype(int) - y.descriptors.astype(int)).max() <= 1
    assert Embedder(lite0, DEFAULT_LONG_SIDES).model_id == f"{lite0.model_id}-ms320+512"
    assert Embedder(lite0, (lite0.input_long_side,)).model_id == lite0.model_id


def test_mutual_matches_agree_with_brute_force():
    rng = np.random.default_rng(0)
    K, m, n, C = 3, 40, 30, 16
    cand = torch.nn.functional.normalize(torch.tensor(rng.normal(size=(K, m, C)), dtype=torch.float32), dim=2)
    query = torch.nn.functional.normalize(torch.tensor(rng.normal(size=(n, C)), dtype=torch.float32), dim=1)
    valid = torch.ones(K, m, dtype=torch.bool)
    valid[1, 25:] = False  # a candidate with fewer cells (padding)
    to_q, sim, mutual = mutual_matches(query, cand, valid)
    for k in range(K):
        S = (cand[k][valid[k]] @ query.T).numpy()  # m_k, n
        for j in range(n):
            i = int(S[:, j].argmax())
            assert to_q[k, j] == i and np.isclose(sim[k, j], S[i, j])
            assert bool(mutual[k, j]) == (int(S[i].argmax()) == j)


def test_settings_for_another_block_fall_back_to_their_own_pass(lite0, onnx):
    """The export outputs block 10 only: local features of block 8 take a partial torch pass, not an error."""
    from vpr.rerank import RerankSettings

    images = [scene(5)]
    settings = RerankSettings(block=8)
    results = []
    for forward in (TorchForward(lite0), onnx):
        extractor = LocalFeatureExtractor(Embedder(lite0, DEFAULT_LONG_SIDES, forward), settings)
        assert extractor.shares_global_pass == (forward is not onnx)
        results.append(extractor.embed_with_local_features(images))
    (d_torch, (l_torch,)), (d_onnx, (l_onnx,)) = results
    assert (d_torch * d_onnx).sum(1).min() > 0.9999 and l_torch.grid == l_onnx.grid
    assert np.abs(l_torch.descriptors.astype(int) - l_onnx.descriptors.astype(int)).max() <= 1


def test_concurrent_exports_of_one_model_both_succeed(lite0, tmp_path):
    """torch.onnx.export refuses to run twice at once in a process (several shards in one process load their
    models together): the exports queue, and the second caller reads the file the first wrote."""
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(2) as pool:
        first, second = pool.map(lambda _: OnnxForward.from_model(lite0, tmp_path, threads=1), range(2))
    assert sorted([first.exported, second.exported]) == [False, True] and first.path == second.path
