"""Re-ranking by spatial verification (vpr.rerank) and the eval report files, on small synthetic data."""

import csv
import json

import cv2
import numpy as np
import pytest
import torch
from PIL import Image

from vpr.errors import CorruptFileError, InputError
from vpr.rerank import (
    LocalFeatureCache,
    LocalFeatureExtractor,
    LocalFeatures,
    RerankSettings,
    features_from_map,
    ransac,
    rerank,
    verify,
)


def scene(seed: int, height: int = 180, width: int = 320) -> np.ndarray:
    """A textured street-like image: many rectangles and blobs of random colours at several scales."""
    rng = np.random.default_rng(seed)
    image = np.full((height, width, 3), rng.uniform(60, 200, 3), np.float32)
    for _ in range(140):
        x, y = int(rng.integers(0, width)), int(rng.integers(0, height))
        w, h = int(rng.integers(4, 40)), int(rng.integers(4, 40))
        colour = tuple(float(c) for c in rng.uniform(0, 255, 3))
        if rng.random() < 0.5:
            cv2.rectangle(image, (x, y), (x + w, y + h), colour, -1)
        else:
            cv2.circle(image, (x, y), max(2, w // 2), colour, -1)
    return np.clip(image, 0, 255).astype(np.uint8)


def warp(image: np.ndarray, seed: int = 0) -> np.ndarray:
    """The same view through a mild random homography (a step to the side, a little zoom and tilt)."""
    rng = np.random.default_rng(seed)
    h, w = image.shape[:2]
    src = np.float32([[0, 0], [w, 0], [w, h], [0, h]])
    dst = (src + rng.uniform(-0.06, 0.06, (4, 2)) * [w, h]).astype(np.float32)
    H = cv2.getPerspectiveTransform(src, dst)
    return cv2.warpPerspective(image, H, (w, h), borderMode=cv2.BORDER_REFLECT)


@pytest.fixture(scope="module")
def lite0():
    from vpr.models import load_model

    return load_model()  # 320 px: local features come from the global pass


SETTINGS = RerankSettings()  # the frozen multi-scale settings (MULTI_SCALE_SETTINGS): both scales exercised


def test_warped_copy_is_reranked_to_the_top(lite0):
    extractor = LocalFeatureExtractor(lite0, SETTINGS)
    gallery = [scene(s) for s in range(8)]
    target = 5
    query = warp(gallery[target], seed=3)
    g_feats = extractor.extract(gallery)
    q_feat = extractor.extract([query], query=True)[0]
    # the global search put the true image last, with the worst distance
    order = [i for i in range(8) if i != target] + [target]
    distances = np.linspace(0.5, 1.2, 8)
    result = rerank(q_feat, [g_feats[i] for i in order], distances, SETTINGS)
    assert order[result.order[0]] == target
    assert result.inliers[-1] >= 3 * np.sort(result.inliers)[-2]  # and clearly so


def test_one_pass_matches_two_passes(lite0):
    """Capturing the block during the global pass gives the same descriptors and local features: with the
    single-scale model at 320 px, and with the multi-scale 320+512 model (the defaults' 512 px features
    come from its 512 pass)."""
    from vpr.embedding import Embedder
    from vpr.multiscale import DEFAULT_LONG_SIDES

    images = [scene(11), scene(12, 240, 320)]
    at_320 = RerankSettings(long_side=320)
    for embedder, settings in ((Embedder(lite0), at_320), (Embedder(lite0, DEFAULT_LONG_SIDES), SETTINGS)):
        extractor = LocalFeatureExtractor(embedder, settings)
        assert extractor.shares_global_pass
        descriptors, local = extractor.embed_with_local_features(images)
        np.testing.assert_allclose(descriptors, embedder.embed_pixels(images), atol=1e-5)
        for a, b in zip(local, extractor.extract(images)):
            assert len(a.levels) == len(b.levels) == len(settings.extra_scales)
            for x, y in zip((a, *a.levels), (b, *b.levels)):
                assert x.grid == y.grid and np.abs(x.descriptors.astype(int) - y.descriptors.astype(int)).max() <= 1
    # the defaults with the single-scale model: a second pass, same global descriptors
    extractor = LocalFeatureExtractor(lite0, SETTINGS)
    assert not extractor.shares_global_pass
    descriptors, local = extractor.embed_with_local_features(images)
    np.testing.assert_allclose(descriptors, Embedder(lite0).embed_pixels(images), atol=1e-5)
    assert local[0].grid == (18, 32)  # 320×180 at 512 px: 512×288, stride 16
    assert [level.grid for level in local[0].levels] == [(11, 20)]  # and at 320 px (the extra scale)


def test_batched_ransac_counts_inliers_of_a_known_homography():
    rng = np.random.default_rng(0)
    K, n, inl = 3, 100, 60
    H = np.array([[1.05, 0.02, 1.5], [-0.01, 0.97, -0.8], [1e-3, -5e-4, 1.0]])
    p = rng.uniform(0, 20, (K, n, 2))
    ph = np.concatenate([p, np.ones((K, n, 1))], -1) @ H.T
    q = ph[..., :2] / ph[..., 2:]
    q[:, inl:] = rng.uniform(0, 20, (K, n - inl, 2))  # 40 % outliers
    q[2] = rng.uniform(0, 20, (n, 2))  # candidate 2: no geometry at all
    mask = torch.ones(K, n, dtype=torch.bool)
    for geometry in ("homography", "fundamental"):
        s = RerankSettings(geometry=geometry, threshold=0.3)
        counts = ransac(
            torch.tensor(p, dtype=torch.float32), torch.tensor(q, dtype=torch.float32), mask, torch.ones(K, n), s
        ).numpy()
        slack = 6 if geometry == "homography" else 12  # an epipolar line also passes near some outliers
        assert inl <= counts[0] <= inl + slack and inl <= counts[1] <= inl + slack, (geometry, counts)
        assert counts[2] < counts[0] / 2, (geometry, counts)


def test_features_from_map_keeps_strongest_cells_and_quantises():
    fmap = torch.randn(16, 6, 10)
    fmap[:, 2, 3] *= 50
    f = features_from_map(fmap, stride=16, max_keypoints=12)
    assert f.count == 12 and f.descriptors.dtype == np.int8 and f.grid == (6, 10)
    assert [3, 2] in f.xy.tolist()
    unit = f.float_descriptors()
    assert torch.allclose(unit.norm(dim=1), torch.ones(12), atol=1e-5)
    half = features_from_map(fmap, stride=16, storage="float16")
    assert half.count == 60 and half.descriptors.dtype == np.float16


def test_cache_round_trip_and_keys(lite0, tmp_path):
    extractor = LocalFeatureExtractor(lite0, SETTINGS)
    cache = LocalFeatureCache(tmp_path, extractor)
    path = tmp_path / "a.jpg"
    Image.fromarray(scene(1)).save(path, quality=95)
    [first] = cache.get_many(["item-a"], [path])
    assert cache.misses == 1 and extractor.images_extracted == 1
    fresh = LocalFeatureCache(tmp_path, extractor)  # a new process: read from disk, not re-extracted
    [again] = fresh.get_many(["item-a"], [path])
    assert fresh.hits == 1 and extractor.images_extracted == 1
    np.testing.assert_array_equal(first.descriptors, again.descriptors)
    np.testing.assert_array_equal(first.xy, again.xy)
    assert first.grid == again.grid and first.stride == again.stride == 16
    files, size = fresh.disk_bytes()
    assert files == 1 and 0 < size < 120_000  # int8, 576 + 240 cells (512 and 320 px) x 112 channels, compressed
    assert [level.grid for level in again.levels] == [level.grid for level in first.levels] == [(11, 20)]
    # a caller on a deadline does not extract: one missing item and it gets None, nothing extracted
    assert fresh.get_many(["item-a", "item-b"], [path, path], extract=False) is None
    assert extractor.images_extracted == 1 and not fresh.path("item-b", path).exists()
    # other settings -> another folder, never mixed
    other = LocalFeatureExtractor(lite0, RerankSettings(max_keypoints=100))
    assert other.settings_id != extractor.settings_id
    assert LocalFeatureCache(tmp_path, other).load("item-a", path) is None
    # the same key at another path (a new capture under the old id) is another entry
    assert fresh.load("item-a", tmp_path / "recaptured.jpg") is None
    # corrupt file -> a clear error
    cache.path("item-a", path).write_bytes(b"not a zip")
    with pytest.raises(CorruptFileError):
        LocalFeatureCache(tmp_path, extractor).load("item-a", path)
    with pytest.raises(CorruptFileError):
        LocalFeatures.from_bytes(b"junk")


def test_levels_round_trip_and_add_inliers():
    import dataclasses

    rng = torch.Generator().manual_seed(0)
    main, extra = torch.randn(112, 6, 10, generator=rng), torch.randn(112, 4, 6, generator=rng)
    f = dataclasses.replace(features_from_map(main, 16), levels=(features_from_map(extra, 16),))
    g = LocalFeatures.from_bytes(f.to_bytes())
    assert len(g.levels) == 1 and g.levels[0].grid == (4, 6)
    np.testing.assert_array_equal(g.levels[0].descriptors, f.levels[0].descriptors)
    assert LocalFeatures.from_bytes(features_from_map(main, 16).to_bytes()).levels == ()  # one-scale files
    two = RerankSettings(extra_scales=(320,))
    one = RerankSettings(extra_scales=())
    both, _ = verify(f, [g], two)
    first, _ = verify(f, [g], one)
    assert both[0] > first[0]  # an identical copy: the extra scale's inliers are added
    assert RerankSettings(long_side=320).extra_scales == ()  # the main scale is not repeated


def test_settings_are_validated():
    with pytest.raises(InputError):
        RerankSettings(geometry="projective")
    with pytest.raises(InputError):
        RerankSettings(illumination="night")


def test_verify_rejects_mixed_settings(lite0):
    a = features_from_map(torch.randn(112, 4, 6), 16)
    b = features_from_map(torch.randn(80, 4, 6), 16)
    with pytest.raises(InputError):
        verify(a, [b])


def _gallery(tmp_path, count=6):
    rows = []
    (tmp_path / "db").mkdir()
    (tmp_path / "q").mkdir()
    for i in range(count):
        image = scene(100 + i)
        Image.fromarray(image).save(tmp_path / "db" / f"g{i}.jpg", quality=95)
        Image.fromarray(warp(image, seed=i)).save(tmp_path / "q" / f"q{i}.jpg", quality=95)
        rows.append((f"{45.07 + i * 0.001:.6f}", "7.68"))
    for name, folder in (("db.csv", "db/g"), ("queries.csv", "q/q")):
        with open(tmp_path / name, "w", newline="") as handle:
            writer = csv.writer(handle)
            writer.writerow(["path", "lat", "lng"])
            writer.writerows([[f"{folder}{i}.jpg", lat, lng] for i, (lat, lng) in enumerate(rows)])
    with open(tmp_path / "truth.csv", "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["query_path", "positive_path"])
        writer.writerows([[f"q/q{i}.jpg", f"db/g{i}.jpg"] for i in range(count)])
    return tmp_path / "db.csv", tmp_path / "queries.csv", tmp_path / "truth.csv"


def test_evaluate_with_rerank_writes_reports(lite0, tmp_path):
    from vpr.api import VPR
    from vpr.embedding import Embedder

    db, queries, truth = _gallery(tmp_path)
    api = VPR(tmp_path / "store", progress=False, embedder=Embedder(lite0))
    api.build("synth", db)
    prepared = api.prepare_rerank("synth")
    assert prepared["files"] == 6 and prepared["bytes_per_image"] > 0
    report = api.evaluate(
        queries, city="synth", k=5, rerank=True, rerank_k=5, out_dir=tmp_path / "out", name="synthetic"
    )
    assert report["recall"]["R@1"] == 1.0 and report["unverified_queries"] == 0
    assert set(report["files"]) == {"json", "markdown", "plot", "failures_png", "failures_html"}
    saved = json.loads((tmp_path / "out" / "report.json").read_text())
    assert saved["model_id"] == lite0.model_id and saved["gallery_versions"] == ["v000001"]
    assert saved["settings"]["rerank"] and saved["settings"]["rerank_k"] == 5
    assert saved["git_commit"] and len(saved["per_query"]) == 6
    assert all(q["first_positive_rank"] == 1 for q in saved["per_query"])
    assert "| R@1 |" in (tmp_path / "out" / "report.md").read_text()
    assert Image.open(tmp_path / "out" / "recall.png").size[0] > 100
    assert Image.open(tmp_path / "out" / "failures.png").size[0] > 100
    # explicit ground truth, no re-ranking: same outputs, ranks by listed positive
    plain = api.evaluate(queries, city="synth", k=5, positives=truth, out_dir=tmp_path / "plain")
    assert plain["positives"] == "explicit list" and len(plain["first_positive_rank"]) == 6
    assert plain["unverified_queries"] is None
    # search with re-ranking returns k predictions with ranks 1..k
    [predictions] = api.search([str(tmp_path / "q" / "q2.jpg")], k=3, rerank=True, rerank_k=5)
    assert [p.rank for p in predictions] == [1, 2, 3] and predictions[0].image_path.endswith("g2.jpg")
    assert all(p.verified for p in predictions)


def test_failure_report_rows(tmp_path):
    from vpr.evaluation import failure_grid, first_positive_ranks_by_path, precision_recall

    Image.fromarray(scene(1)).save(tmp_path / "a.jpg")
    rows = [{"query": str(tmp_path / "a.jpg"), "top1": str(tmp_path / "a.jpg"), "truth": None}]
    assert failure_grid(rows, tmp_path / "f.png") == 1 and (tmp_path / "f.png").exists()
    # exact-frame protocol: ignored neighbours take no rank
    ranks = first_positive_ranks_by_path(["q"], [["n1", "n2", "p", "x"]], {"q": {"p"}}, {"q": {"n1", "n2"}})
    assert ranks == [1]
    _, _, ap = precision_recall(np.array([0.9, 0.8, 0.1]), np.array([True, True, False]))
    assert ap == pytest.approx(2 / 3)


def test_cli_eval_rerank(lite0, tmp_path, capsys, monkeypatch):
    from vpr.cli import main

    db, queries, _ = _gallery(tmp_path, count=4)
    store = str(tmp_path / "store")
    monkeypatch.setenv("VPR_STORE", store)
    main(["--quiet", "gallery", "build", "synth", str(db)])
    capsys.readouterr()
    main(
        [
            "--quiet",
            "eval",
            "--queries",
            str(queries),
            "--city",
            "synth",
            "--rerank",
            "--rerank-k",
            "4",
            "-k",
            "4",
            "--out",
            str(tmp_path / "out"),
        ]
    )
    out = capsys.readouterr().out
    assert "re-ranking top 4" in out and "R@1 1.000" in out
    assert (tmp_path / "out" / "report.json").exists() and (tmp_path / "out" / "recall.png").exists()


def test_a_merge_with_an_unverified_city_is_the_global_ranking():
    """Verified cities merge by fused score; once one city answered unverified (its features were not ready),
    the query's merged answer is by distance over all cities, re-ranked lists included."""
    from vpr.search import Hit, merge_hits

    verified = [Hit(0.5, None, 1, score=30.0, inliers=30), Hit(0.2, None, 2, score=10.0, inliers=10)]
    other = [Hit(0.4, None, 3, score=20.0, inliers=20)]
    unverified = [Hit(0.1, None, 4), Hit(0.45, None, 5)]
    assert [h.position for h in merge_hits([verified, other], 3, True)] == [1, 3, 2]
    assert [h.position for h in merge_hits([verified, unverified], 4, True)] == [4, 2, 5, 1]
    assert [h.position for h in merge_hits([[], unverified], 1, True)] == [4]


def test_overtaking_the_global_first_needs_clearly_more_inliers():
    """With overtake settings, a candidate passes the global first only with more than ratio × its
    inliers + margin; the other candidates keep their plain fused order among themselves."""
    from vpr.rerank.reranker import fused_scores

    distances = np.array([0.60, 0.70, 0.80, 0.90])
    plain = fused_scores([20, 26, 10, 25], distances, RerankSettings(overtake_ratio=1.0, overtake_margin=0.0))
    assert np.argmax(plain) == 1  # plain fusion: six more inliers win
    strict = RerankSettings(overtake_ratio=1.25, overtake_margin=2.0)
    held = fused_scores([20, 26, 10, 25], distances, strict)
    assert np.argmax(held) == 0  # 26 < 1.25 × 20 + 2: the global first stays
    assert list(np.argsort(-held[1:], kind="stable")) == list(np.argsort(-plain[1:], kind="stable"))
    overtaken = fused_scores([20, 40, 10, 25], distances, strict)
    assert np.argmax(overtaken) == 1  # 40 > 27: clearly stronger, so it overtakes
    assert fused_scores([7], [0.5], strict)[0] == pytest.approx(7 + 0.75)


@pytest.mark.parametrize("field,value", [("overtake_ratio", 0.9), ("overtake_margin", -1.0)])
def test_overtake_settings_are_checked(field, value):
    with pytest.raises(InputError, match="overtake_ratio must be >= 1"):
        RerankSettings(**{field: value})
