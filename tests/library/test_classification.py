"""The classification alternative (vpr.training.classification): the CosFace and ArcFace logits and the
cell × heading-bin classes and their groups, against hand-computed examples. The short training run is in
test_training.py, beside the triplet one, on the same tiny cities."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch

from vpr.datasets import ImageRecord
from vpr.errors import InputError
from vpr.geo import offset_to_lat_lng
from vpr.training import TrainSettings
from vpr.training.classification import MarginCosineHead, cell_classes, margin_logits, record_classes

COSINE = torch.tensor([[0.6, 0.2, -0.1], [0.0, 0.5, 0.8], [-0.95, 0.3, 0.1]])
LABELS = torch.tensor([0, 2, 0])


def test_cosface_subtracts_the_margin_from_the_target_cosine_alone_and_scales_every_logit():
    logits = margin_logits(COSINE, LABELS, "cosface", scale=10.0, margin=0.4)
    expected = torch.tensor([[2.0, 2.0, -1.0], [0.0, 5.0, 4.0], [-13.5, 3.0, 1.0]])  # 10·(0.6 − 0.4) = 2 …
    torch.testing.assert_close(logits, expected)


def test_arcface_adds_the_margin_to_the_target_angle():
    logits = margin_logits(COSINE, LABELS, "arcface", scale=10.0, margin=0.5)
    # cos(acos 0.6 + 0.5) = 0.6 cos 0.5 − 0.8 sin 0.5 = 0.143009; cos(acos 0.8 + 0.5) = 0.414411
    # θ = acos(−0.95) = 2.82 rad > π − 0.5: the fallback, −0.95 − 0.5 sin 0.5 = −1.189713
    expected = torch.tensor([[1.43009, 2.0, -1.0], [0.0, 5.0, 4.14411], [-11.89713, 3.0, 1.0]])
    torch.testing.assert_close(logits, expected, atol=1e-4, rtol=0)
    assert math.isclose(math.cos(math.acos(0.6) + 0.5), 0.143009, abs_tol=1e-6)  # the hand computation
    with pytest.raises(InputError, match="margin kind"):
        margin_logits(COSINE, LABELS, "sphereface", 10.0, 0.5)


def test_the_head_takes_cosines_of_unit_vectors_and_its_gradient_is_finite_at_a_perfect_match():
    head = MarginCosineHead(dim=2, classes=2, kind="arcface", scale=30.0, margin=0.5)
    with torch.no_grad():
        head.weight.copy_(torch.tensor([[3.0, 0.0], [0.0, 0.5]]))  # lengths do not matter
    descriptors = torch.tensor([[2.0, 0.0]], requires_grad=True)
    logits = head(descriptors, torch.tensor([0]))
    torch.testing.assert_close(logits, torch.tensor([[30.0 * math.cos(0.5), 0.0]]))
    torch.nn.functional.cross_entropy(logits, torch.tensor([0])).backward()
    assert torch.isfinite(descriptors.grad).all() and torch.isfinite(head.weight.grad).all()


# Eight images in 10 m cells and 90° bins; N = 2 cells and L = 2 bins between classes of one group.
EAST = [5.0, 7.0, 15.0, 25.0, 5.0, 5.0, -3.0, 5.0]
NORTH = [5.0, 2.0, 5.0, 5.0, 5.0, 5.0, 5.0, 5.0]
HEADING = [10.0, 80.0, 10.0, 10.0, 190.0, 100.0, 0.0, -10.0]  # -10° is 350°: bin 3


def test_images_are_classed_by_cell_and_heading_bin_and_grouped_n_cells_and_l_bins_apart():
    classes = cell_classes(np.array(EAST), np.array(NORTH), np.array(HEADING), 10.0, 90.0, 2, 2)
    # (cell east, cell north, bin), sorted: the cell at −3 m east is cell −1
    assert classes.class_keys == [(-1, 0, 0), (0, 0, 0), (0, 0, 1), (0, 0, 2), (0, 0, 3), (1, 0, 0), (2, 0, 0)]
    assert classes.image_class.tolist() == [1, 1, 5, 6, 3, 2, 0, 4]
    # groups by (east mod 2, north mod 2, bin mod 2), largest first: (0,0,0) holds cells 0 and 2 and the
    # opposite bins 0 and 2 of cell 0; (0,0,1) before (1,0,0) on a tie
    assert [g.tolist() for g in classes.groups] == [[1, 3, 6], [2, 4], [0, 5]]
    images, rows = classes.group_images(0)
    assert images.tolist() == [0, 1, 3, 4] and rows.tolist() == [0, 0, 2, 1]  # rows of the group's head
    # classes too small are not trained; without headings a class is a cell
    two = cell_classes(np.array(EAST), np.array(NORTH), np.array(HEADING), 10.0, 90.0, 2, 2, min_class_images=2)
    assert two.image_class.tolist() == [0, 0, -1, -1, -1, -1, -1, -1] and [g.tolist() for g in two.groups] == [[0]]
    cells = cell_classes(np.array(EAST), np.array(NORTH), None, 10.0, 90.0, 2, 2)
    assert cells.class_keys == [(-1, 0, 0), (0, 0, 0), (1, 0, 0), (2, 0, 0)] and not cells.uses_headings
    assert [g.tolist() for g in cells.groups] == [[1, 3], [0, 2]]


def test_no_two_classes_of_a_group_are_neighbours():
    rng = np.random.default_rng(5)
    east, north, heading = rng.uniform(-200, 200, 500), rng.uniform(-200, 200, 500), rng.uniform(0, 360, 500)
    classes = cell_classes(east, north, heading, 10.0, 30.0, 5, 2)
    assert sum(len(g) for g in classes.groups) == len(classes.class_keys) and len(classes.groups) == 5 * 5 * 2
    for group in classes.groups:
        for a, b in itertools.combinations([classes.class_keys[c] for c in group], 2):
            de, dn, db = abs(a[0] - b[0]), abs(a[1] - b[1]), abs(a[2] - b[2])
            assert max(de, dn) >= 5 or (de == dn == 0 and min(db, 12 - db) >= 2)


def test_a_set_missing_headings_is_classed_by_cell_alone(caplog):
    lat, lng = offset_to_lat_lng(45.0, 7.0, np.array([0.0, 1.0, 30.0, 31.0]), np.zeros(4))
    records = [ImageRecord(f"/x/{i}.jpg", float(a), float(b), heading=h) for i, (a, b, h) in
               enumerate(zip(lat, lng, [0.0, 180.0, None, 90.0]))]  # fmt: skip
    classes = record_classes(records, 10.0, 30.0, 5, 2, min_class_images=2)
    assert not classes.uses_headings and "no heading" in caplog.text
    assert len(classes.class_keys) == 2 and classes.image_class.tolist() in ([0, 0, 1, 1], [1, 1, 0, 0])
    with pytest.raises(InputError, match="no class"):
        record_classes(records, 10.0, 30.0, 5, 2, min_class_images=3)


def test_classification_settings_resolve_their_defaults_and_refuse_what_cannot_work():
    cosface = TrainSettings(out_dir="x", method="cosface")
    assert (cosface.lr, cosface.batch_size, cosface.class_margin) == (1e-3, 32, 0.4)
    assert TrainSettings(out_dir="x").lr == 1e-4 and TrainSettings(out_dir="x", method="arcface").class_margin == 0.5
    with pytest.raises(InputError, match="method"):
        TrainSettings(out_dir="x", method="softmax")
    with pytest.raises(InputError, match="heading_bin_deg"):
        TrainSettings(out_dir="x", method="cosface", heading_bin_deg=50.0)  # 7.2 bins
    with pytest.raises(InputError, match="heading_bin_deg"):
        TrainSettings(out_dir="x", method="cosface", heading_bin_deg=120.0)  # 3 bins, L = 2
    assert TrainSettings(out_dir="x", method="cosface", fda_band=0.05, revgrad_weight=0.1).fda_band == 0.05


def test_an_epoch_of_more_images_than_its_group_takes_further_passes_each_in_its_own_order():
    from types import SimpleNamespace

    from vpr.training.classification import ClassificationObjective

    lat, lng = offset_to_lat_lng(45.0, 7.0, np.array([0.0, 1.0, 2.0, 30.0, 31.0]), np.zeros(5))
    records = [ImageRecord(f"/x/{i}.jpg", float(a), float(b), heading=0.0) for i, (a, b) in enumerate(zip(lat, lng))]
    settings = TrainSettings(out_dir="x", method="cosface", group_gap=1, heading_gap=1, images_per_epoch=7)
    trainable = SimpleNamespace(model=SimpleNamespace(descriptor_dim=4), device="cpu")
    data = SimpleNamespace(gallery=records[:3], queries=records[3:])
    objective = ClassificationObjective(settings, trainable, data, np.random.default_rng(0))
    order = objective.epoch_order(1)  # one group of both classes: 5 images
    assert len(order) == 7 and sorted(order[:5].tolist()) == [0, 1, 2, 3, 4] and len(set(order[5:].tolist())) == 2
    assert objective.describe() == {"classes": [2], "groups": 1, "headings": True}
