"""Training (vpr.training): the loss against a hand-computed example, the mining, the frozen/trained split of
the backbone, and a short bounded run on a tiny synthetic city whose checkpoint the library then serves."""

from __future__ import annotations

import csv
import dataclasses

import numpy as np
import pytest
import torch

from tests.support.factories import tiny_training_sets
from vpr.api import VPR
from vpr.embedding import Embedder
from vpr.errors import InputError
from vpr.forward import build_forward
from vpr.models import load_model, read_checkpoint
from vpr.training import NegativeMiner, TrainingSet, TrainSettings, train, triplet_loss
from vpr.training.adaptation import GradientReversal, fda, is_night
from vpr.training.augment import Augmentation, augment, perspective_coefficients
from vpr.training.hardware import Precision, training_device
from vpr.training.synthetic_data import training_city
from vpr.training.trainer import CachedTrunk, Trainable

SIDE = 64  # the test's input size: small enough for a run of a few steps in seconds


def test_the_triplet_loss_matches_a_hand_computed_example():
    q = torch.tensor([1.0, 0.0])
    p = torch.tensor([0.8, 0.6])  # ‖q − p‖² = 0.04 + 0.36 = 0.4
    n = torch.tensor([[0.0, 1.0], [1.0, 0.0]])  # ‖q − n‖² = 2 and 0
    # max(0, 0.1 + 0.4 − 2) + max(0, 0.1 + 0.4 − 0) = 0 + 0.5
    assert float(triplet_loss(q, p, n, margin=0.1)) == pytest.approx(0.5)
    assert float(triplet_loss(q, q, n[:1], margin=0.1)) == 0.0  # the negative is far enough: no loss
    q.requires_grad_(True)
    triplet_loss(q, p, n, margin=0.1).backward()
    assert q.grad is not None and torch.allclose(q.grad, 2 * (q - p).detach() - 2 * (q - n[1]).detach())


def test_mining_picks_the_hardest_negatives_by_the_cache_and_keeps_the_previous_ones():
    gallery = np.array([[float(i), 0.0] for i in range(10)], np.float32)  # distance to the origin = i²
    miner = NegativeMiner(pool=1000, hardest=3, seed=1)
    miner.refresh(gallery)
    negatives = np.array([2, 3, 5, 7, 8, 9])
    assert list(miner.hard_negatives(0, np.zeros(2, np.float32), negatives)) == [2, 3, 5]
    # a pool of one draws a single random negative, but the previous hard ones stay candidates
    small = NegativeMiner(pool=1, hardest=3, seed=1)
    small.refresh(gallery)
    small.previous[0] = np.array([2, 3, 5])
    assert list(small.hard_negatives(0, np.zeros(2, np.float32), negatives)) == [2, 3, 5]
    with pytest.raises(RuntimeError, match="refresh"):
        NegativeMiner().hard_negatives(0, np.zeros(2, np.float32), negatives)


@pytest.mark.parametrize("name", ["lite0-gem", "resnet18-gem"])
def test_the_backbone_stages_fold_into_its_forward_pass(name):
    model = load_model(name, input_long_side=SIDE)
    x = torch.randn(2, 3, SIDE, SIDE)
    stages = model.backbone.stages()
    with torch.inference_mode():
        cached = x
        for _, step in stages[:-2]:  # the frozen part, as the trainer caches it
            cached = step(cached)
        tail = cached
        for _, step in stages[-2:]:
            tail = step(tail)
        torch.testing.assert_close(model.aggregate(tail), model(x))


@pytest.fixture(scope="module")
def tiny_sets(tmp_path_factory):
    folder = tmp_path_factory.mktemp("training-data")
    return tiny_training_sets(folder)


def test_a_bounded_run_writes_a_checkpoint_the_library_serves_and_resumes(tmp_path, tiny_sets):
    train_set, val_set = tiny_sets
    settings = TrainSettings(
        out_dir=tmp_path / "run", input_long_side=SIDE, epochs=2, queries_per_epoch=6, batch_size=2, lr=1e-3,
        negatives_pool=50, cache_refresh=4, max_steps=4, progress=False,
    )  # fmt: skip
    result = train(settings, train_set, val_set)
    assert [row["epoch"] for row in result.history] == [0, 1, 2] and result.history[-1]["step"] == 4
    rows = list(csv.DictReader(open(tmp_path / "run" / "metrics.csv")))
    assert [row["epoch"] for row in rows] == ["0", "1", "2"] and (tmp_path / "run" / "metrics.png").stat().st_size
    assert (tmp_path / "run" / "mining-cache.npy").exists()
    provenance = read_checkpoint(result.checkpoint).extra["provenance"]
    assert provenance["seed"] == 0 and "train-1000" in provenance["data"]["train"] and "commit" in provenance
    assert provenance["device"] == ("cuda (mixed precision)" if torch.cuda.is_available() else "cpu")
    pretrained = load_model(input_long_side=SIDE)
    trained = load_model(checkpoint=result.checkpoint)
    assert trained.model_id == result.model_id
    # the best validation R@5 is kept, the starting point competing (the first epoch wins a tie)
    best = max(result.history, key=lambda row: (row["val_r@5"], -row["epoch"]))
    assert read_checkpoint(result.checkpoint).extra["provenance"]["epoch"] == best["epoch"]
    assert (trained.model_id == pretrained.model_id) == (best["epoch"] == 0)  # new weights: a new id
    state = torch.load(tmp_path / "run" / "state.pt", weights_only=False)["model"]
    assert any(not torch.equal(state[k], v) for k, v in pretrained.state_dict().items())  # it did train

    # served as it was trained: the trainer's descriptors (cached frozen maps + trained stages) are the
    # embedder's for the checkpoint
    paths = [r.path for r in val_set.queries[:4]]
    stages = trained.backbone.stages()
    trunk = CachedTrunk(trained, stages[:-2], paths, progress=False)
    trainer_view = Trainable(trained, stages[-2:], trunk)
    served = Embedder(trained).embed_files(paths)
    cosine = (trainer_view.descriptors(paths) * served).sum(axis=1)
    assert cosine.min() >= 0.999, cosine
    # and ONNX Runtime, the embedders' engine, agrees with torch on the trained weights
    onnx = Embedder(trained, forward=build_forward("onnxruntime", trained, threads=1, cache_dir=tmp_path / "onnx"))
    assert (onnx.embed_files(paths) * served).sum(axis=1).min() >= 0.999

    # a gallery of the trained model, searched through the library's API with the checkpoint
    api = VPR(tmp_path / "store", checkpoint=result.checkpoint, long_sides=(), progress=False)
    assert api.embedder.model_id == result.model_id
    api.build("florence", [r for r in val_set.gallery])
    [predictions] = api.search([val_set.gallery[5].path], k=1)
    assert predictions[0].pano_id == val_set.gallery[5].pano_id

    # a second run in the same folder resumes after the last epoch instead of starting again
    more = train(TrainSettings(**{**settings.__dict__, "epochs": 3, "max_steps": 6}), train_set, val_set)
    assert [row["epoch"] for row in more.history] == [0, 1, 2, 3] and more.history[-1]["step"] == 6


def test_bad_settings_and_data_are_named():
    with pytest.raises(InputError, match="batch_size"):
        TrainSettings(out_dir="x", batch_size=0)
    with pytest.raises(InputError, match="training seeds start at 1000"):
        training_city("/tmp/unused", 23)


def test_joined_training_cities_never_pair_places_across_cities(tiny_sets):
    joined = TrainingSet.joined(list(tiny_sets))
    assert len(joined.queries) == sum(len(s.queries) for s in tiny_sets)
    for query, positives, negatives in zip(joined.queries, joined.positives, joined.negatives):
        assert {joined.gallery[i].city for i in positives} <= {query.city}
        assert {joined.gallery[i].city for i in negatives} == {s.gallery[0].city for s in tiny_sets}


def test_fda_with_no_band_returns_the_source_and_a_wider_band_takes_the_targets_low_frequencies():
    rng = np.random.default_rng(3)
    source = rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)
    target = np.clip(rng.normal(40, 10, (48, 64, 3)), 0, 255).astype(np.uint8)  # dark, like a night image
    same = fda(source, target, 0.0)
    assert same.dtype == np.uint8 and same.shape == source.shape and np.array_equal(same, source)

    def low_amplitude(image):
        spectrum = np.abs(np.fft.fftshift(np.fft.fft2(image.astype(np.float64), axes=(0, 1)), axes=(0, 1)))
        return spectrum[22:27, 30:35]  # the centre: the lowest frequencies

    gaps = [np.abs(low_amplitude(fda(source, target, band)) - low_amplitude(target)).mean() for band in (0.03, 0.06)]
    assert gaps[1] < gaps[0] < np.abs(low_amplitude(source) - low_amplitude(target)).mean()
    assert fda(source, target, 0.05).mean() < source.mean() - 20  # it took the dark target's light
    with pytest.raises(InputError, match="band"):
        fda(source, target, 0.7)


def test_gradient_reversal_negates_and_scales_gradients():
    x = torch.tensor([1.0, -2.0, 3.0], requires_grad=True)
    y = GradientReversal(0.5)(x)
    assert torch.equal(y, x)
    (y * torch.tensor([1.0, 2.0, 3.0])).sum().backward()
    assert torch.equal(x.grad, torch.tensor([-0.5, -1.0, -1.5]))


def test_a_run_with_fda_and_gradient_reversal_trains(tmp_path, tiny_sets):
    train_set, val_set = tiny_sets
    settings = TrainSettings(
        out_dir=tmp_path / "adapted", input_long_side=SIDE, epochs=1, queries_per_epoch=4, batch_size=2,
        negatives_pool=50, max_steps=2, fda_band=0.05, fda_weight=0.5, revgrad_weight=0.1, progress=False,
    )  # fmt: skip
    result = train(settings, train_set, val_set)
    assert [row["epoch"] for row in result.history] == [0, 1] and result.history[1]["loss"] > 0
    state = torch.load(tmp_path / "adapted" / "state.pt", weights_only=False)
    assert state["domain"] is not None and "classify.weight" in state["domain"]


def test_a_cosface_run_with_fda_and_gradient_reversal_trains_the_domain_head(tmp_path, tiny_sets):
    train_set, val_set = tiny_sets
    settings = TrainSettings(
        out_dir=tmp_path / "cosface-adapted", method="cosface", input_long_side=SIDE, epochs=1, batch_size=8,
        cell_m=30.0, heading_bin_deg=90.0, group_gap=1, heading_gap=1, fda_band=0.05, fda_weight=0.5,
        revgrad_weight=0.1, max_steps=2, progress=False,
    )  # fmt: skip
    result = train(settings, train_set, val_set)
    assert result.history[1]["loss"] > 0
    state = torch.load(tmp_path / "cosface-adapted" / "state.pt", weights_only=False)
    assert "classify.weight" in state["domain"]
    # the domain head learns at the heads' rate, beside them in SGD's second group
    heads = sum(1 for _ in state["heads"])
    assert len(state["optimizer"]["param_groups"][1]["params"]) == heads + 2
    day = [r for r in train_set.queries if not is_night(r)]
    assert day and len(day) < len(train_set.queries)  # both domains, so FDA has night styles to take
    with pytest.raises(InputError, match="day and night"):
        only_day = dataclasses.replace(train_set, queries=day)
        train(dataclasses.replace(settings, out_dir=tmp_path / "day-only"), only_day, val_set)


def test_a_cosface_run_trains_a_descriptor_model_its_loss_falling_and_resumes(tmp_path, tiny_sets):
    train_set, val_set = tiny_sets
    # one group of 30 m cells × 90° bins, so every epoch trains the same classes and the losses compare
    settings = TrainSettings(
        out_dir=tmp_path / "cosface", method="cosface", input_long_side=SIDE, epochs=3, batch_size=8,
        cell_m=30.0, heading_bin_deg=90.0, group_gap=1, heading_gap=1, progress=False,
    )  # fmt: skip
    result = train(settings, train_set, val_set)
    losses = [row["loss"] for row in result.history[1:]]
    assert len(losses) == 3 and losses[-1] < losses[0], losses
    state = torch.load(tmp_path / "cosface" / "state.pt", weights_only=False)
    assert state["heads"] and state["optimizer"]["param_groups"][1]["lr"] == 1e-2  # the heads' own rate
    assert isinstance(state["optimizer"]["param_groups"][0].get("momentum"), float)  # SGD
    # the checkpoint is the descriptor model alone, served like a triplet run's
    checkpoint = read_checkpoint(result.checkpoint)
    provenance = checkpoint.extra["provenance"]
    assert provenance["settings"]["method"] == "cosface" and provenance["data"]["groups"] == 1
    trained = load_model(checkpoint=result.checkpoint)
    assert trained.model_id == result.model_id and set(checkpoint.state_dict) == set(trained.state_dict())
    served = Embedder(trained).embed_files([r.path for r in val_set.queries[:2]])
    assert served.shape == (2, trained.descriptor_dim) and np.allclose(np.linalg.norm(served, axis=1), 1, atol=1e-3)
    more = train(TrainSettings(**{**settings.__dict__, "epochs": 4}), train_set, val_set)
    assert [row["epoch"] for row in more.history] == [0, 1, 2, 3, 4]


def test_an_augmented_copy_keeps_shape_and_dtype_and_each_transform_acts():
    rng = np.random.default_rng(5)
    image = np.zeros((60, 80, 3), np.uint8)
    image[:, :, 0] = np.linspace(0, 255, 80, dtype=np.uint8)  # a red ramp, so saturation and geometry show
    image[20:40, 30:50] = 200
    still = Augmentation(brightness=0, contrast=0, saturation=0, perspective=0, rotation_deg=0)
    assert np.array_equal(augment(image, still, rng), image)
    for change in ({"brightness": 0.5}, {"saturation": 0.9}, {"perspective": 0.2}, {"rotation_deg": 20}):
        copy = augment(image, dataclasses.replace(still, **change), rng)
        assert copy.shape == image.shape and copy.dtype == np.uint8
        assert np.abs(copy.astype(int) - image).mean() > 1, change
    corners = np.array([[0, 0], [80, 0], [80, 60], [0, 60]], np.float64)
    moved = corners + [[3, -2], [-4, 1], [2, 5], [-1, -3]]
    a, b, c, d, e, f, g, h = perspective_coefficients(corners, moved)
    for (x, y), (u, v) in zip(corners, moved):  # Pillow's mapping sends each output corner to its input
        w = g * x + h * y + 1
        assert (a * x + b * y + c) / w == pytest.approx(u) and (d * x + e * y + f) / w == pytest.approx(v)
    with pytest.raises(InputError, match="rotation_deg"):
        Augmentation(rotation_deg=90)
    with pytest.raises(InputError, match="saturation"):
        Augmentation(saturation=1.5)
    with pytest.raises(InputError, match="uint8"):
        augment(image.astype(np.float32), still, rng)


def test_a_run_with_augmented_copies_draws_them_in_training_and_never_when_describing(tmp_path, tiny_sets):
    train_set, val_set = tiny_sets
    settings = TrainSettings(
        out_dir=tmp_path / "augmented", input_long_side=SIDE, epochs=1, queries_per_epoch=4, batch_size=2,
        negatives_pool=50, max_steps=2, augment_copies=2, progress=False,
    )  # fmt: skip
    result = train(settings, train_set, val_set)
    assert [row["epoch"] for row in result.history] == [0, 1] and result.history[1]["loss"] > 0
    # copies live in the cache beside their original, under keys of their own
    model = load_model(input_long_side=SIDE)
    stages = model.backbone.stages()
    query = train_set.queries[0].path
    trunk = CachedTrunk(model, stages[:-2], [query], progress=False)
    trunk.add_copies([query], 2, settings.augmentation, np.random.default_rng(0))
    assert set(trunk.maps) == {query, f"{query}#aug0", f"{query}#aug1"}
    assert not torch.equal(trunk[query], trunk[f"{query}#aug0"])
    trainable = Trainable(model, stages[-2:], trunk, np.random.default_rng(1))
    assert {trainable.view(query) for _ in range(40)} == set(trunk.maps)  # the original or either copy
    described = trainable.descriptors([query] * 3)
    assert np.array_equal(described[0], described[1]) and np.array_equal(described[1], described[2])
    assert trainable.augmenting  # describing left training's draws on


def test_the_device_is_chosen_by_what_torch_sees_and_a_missing_gpu_is_named():
    if torch.cuda.is_available():
        assert training_device("auto").type == "cuda" and Precision(training_device("auto")).mixed
    else:
        assert training_device("auto").type == "cpu" and not Precision(training_device("auto")).mixed
        with pytest.raises(InputError, match="no GPU"):
            training_device("cuda")
    with pytest.raises(InputError, match="device must be one of"):
        training_device("tpu")
    with pytest.raises(InputError, match="augment_copies"):
        TrainSettings(out_dir="x", augment_copies=-1)
