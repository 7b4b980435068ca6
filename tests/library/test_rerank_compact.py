"""Compact gallery local features (vpr.rerank): the packed format, its size on a 512² crop, the settings id."""

import dataclasses

import numpy as np
import pytest
import torch

from tests.library.test_rerank import scene, warp
from vpr.errors import CorruptFileError, InputError
from vpr.rerank import (
    COMPACT_SETTINGS,
    MULTI_SCALE_SETTINGS,
    LocalFeatureCache,
    LocalFeatureExtractor,
    LocalFeatures,
    RerankSettings,
    features_from_map,
    verify,
)
from vpr.rerank.projection import pca_fitted_on, pca_projection

COMPACT_BUDGET = 8192  # bytes per gallery crop on disk (issue 12, item 3)


@pytest.fixture(scope="module")
def lite0():
    from vpr.models import load_model

    return load_model()


def _two_scales(storage="binary", keypoints=(40, 12), projection=None):
    rng = torch.Generator().manual_seed(0)
    main, extra = torch.randn(112, 8, 10, generator=rng), torch.randn(112, 5, 6, generator=rng)
    f = features_from_map(main, 16, keypoints[0], storage, "center", projection)
    g = features_from_map(extra, 16, keypoints[1], storage, "center", projection)
    return dataclasses.replace(f, levels=(g,))


@pytest.mark.parametrize("storage, projection", [("binary", None), ("int8", 32), ("binary", 64), ("float16", None)])
def test_compact_features_round_trip(storage, projection):
    f = _two_scales(storage, projection=pca_projection(projection) if projection else None)
    assert f.compact
    data = f.to_bytes()
    assert data.startswith(b"VLF1")  # the packed format: no npz headers, no coordinates
    g = LocalFeatures.from_bytes(data)
    for a, b in zip((f, *f.levels), (g, *g.levels)):
        assert b.descriptors.dtype == a.descriptors.dtype and b.descriptors.shape == a.descriptors.shape
        np.testing.assert_array_equal(a.descriptors, b.descriptors)
        np.testing.assert_array_equal(a.xy, b.xy)
        assert a.grid == b.grid and a.stride == b.stride
    assert g.count == 40 and g.levels[0].count == 12 and g.dims == (projection or 112)
    unit = g.float_descriptors()
    assert unit.shape == (40, projection or 112)
    assert torch.allclose(unit.norm(dim=1), torch.ones(40), atol=1e-3)
    if storage == "binary":
        assert g.descriptors.shape == (40, (projection or 112) // 8)  # 8 signs a byte, in memory too


def test_full_features_keep_the_npz_format():
    rng = torch.Generator().manual_seed(1)
    f = features_from_map(torch.randn(112, 6, 10, generator=rng), 16)
    assert not f.compact and f.to_bytes()[:2] == b"PK"  # full maps: the npz files of the served settings
    np.testing.assert_array_equal(LocalFeatures.from_bytes(f.to_bytes()).descriptors, f.descriptors)


def test_damaged_packed_files_are_corrupt():
    data = _two_scales().to_bytes()
    for damaged in (data[:12], data[:-5], data[:4] + b"\x09" + data[5:], data + b"x"):
        with pytest.raises(CorruptFileError):
            LocalFeatures.from_bytes(damaged)


def test_binary_codes_match_by_hamming():
    f = _two_scales("binary")
    d = f.float_descriptors()
    bits = np.unpackbits(f.descriptors, axis=1).astype(int)
    hamming = (bits[0] != bits[1]).sum()
    assert float(d[0] @ d[1]) == pytest.approx(1 - 2 * hamming / 112, abs=1e-5)


def test_compact_format_fits_the_budget_on_a_512_crop(lite0, tmp_path):
    extractor = LocalFeatureExtractor(lite0, COMPACT_SETTINGS)
    crop = scene(5, 512, 512)
    [features] = extractor.extract([crop])
    assert features.grid == (32, 32) and [level.grid for level in features.levels] == [(20, 20)]
    cache = LocalFeatureCache(tmp_path, extractor)
    size = cache.store("crop", "crop.jpg", features)  # what the gallery cache writes
    assert size <= COMPACT_BUDGET, size
    again = LocalFeatureCache(tmp_path, extractor).load("crop", "crop.jpg")
    np.testing.assert_array_equal(again.descriptors, features.descriptors)
    assert again.descriptors.dtype == np.uint8 and again.count == COMPACT_SETTINGS.max_keypoints
    assert [level.count for level in again.levels] == [COMPACT_SETTINGS.extra_keypoints]
    full = len(LocalFeatureExtractor(lite0, MULTI_SCALE_SETTINGS).extract([crop])[0].to_bytes())
    assert full > 10 * size  # against the full-size features of the same crop


def test_the_query_keeps_every_cell_under_full_query(lite0):
    extractor = LocalFeatureExtractor(lite0, COMPACT_SETTINGS)
    image = scene(7, 288, 512)
    [gallery] = extractor.extract([image])
    [query] = extractor.extract([warp(image, seed=3)], query=True)
    if COMPACT_SETTINGS.full_query:
        assert query.count == query.grid[0] * query.grid[1] and query.descriptors.dtype == np.int8
    assert gallery.compact and query.dims == gallery.dims
    inliers, _ = verify(query, [gallery], COMPACT_SETTINGS)
    assert inliers[0] > COMPACT_SETTINGS.min_matches


def test_a_changed_format_changes_the_settings_id(lite0):
    base = LocalFeatureExtractor(lite0, MULTI_SCALE_SETTINGS).settings_id
    changes = [
        {"storage": "binary"},
        {"max_keypoints": 256},
        {"max_keypoints": 256, "extra_keypoints": 64},
        {"projection": 32},
        {"full_query": True},
    ]
    ids = {LocalFeatureExtractor(lite0, dataclasses.replace(MULTI_SCALE_SETTINGS, **c)).settings_id for c in changes}
    assert len(ids) == len(changes) and base not in ids
    assert LocalFeatureExtractor(lite0, COMPACT_SETTINGS).settings_id != base
    # the full-size settings' id names none of the compact fields (their cached files stay valid)
    assert set(MULTI_SCALE_SETTINGS.extraction_dict()) == {
        "block",
        "long_side",
        "max_keypoints",
        "storage",
        "transform",
        "extra_scales",
    }


def test_compact_settings_are_validated():
    with pytest.raises(InputError):
        RerankSettings(storage="int4")
    with pytest.raises(InputError):
        RerankSettings(projection=20)  # not a multiple of 8
    with pytest.raises(InputError):
        RerankSettings(extra_keypoints=4)
    with pytest.raises(InputError):
        pca_projection(200)
    assert "seed 1000" in pca_fitted_on()  # the shipped PCA names its fit data
    levels = RerankSettings(max_keypoints=300, extra_keypoints=90).levels()
    assert [s.max_keypoints for s in levels] == [300, 90]
