"""The training issue's acceptance: a short run, bounded in steps, on synthetic training cities lifts
global R@1 on held-out synthetic cities, whose seeds no run trains on, by at least 0.05.

Both models are measured on one cache of the frozen stages' maps (they share those weights), each
through its own trained stages: that is the embedder's answer to within the cosine of 0.999 that
test_training's round trip holds, at a fraction of the cost.

The recipe (six cities of 360 queries, the 1x1 head and GeM trained, Adam at 2e-4, 600 steps of 4
queries) is the one README "Training" measured. The held-out figure pools three cities (360 queries):
one city's gain varied from 0.00 to +0.16 between runs and cities, so one city alone would test luck."""

from __future__ import annotations

import numpy as np

from vpr.models import load_model
from vpr.training import TrainSettings, train
from vpr.training.synthetic_data import training_cities, training_city
from vpr.training.trainer import CachedTrunk, Trainable, recalls

TRAINING_SEEDS = range(1010, 1016)
VALIDATION_SEED = 1001
HELD_OUT_SEEDS = (1002, 1003, 1004)
SIDE = 160
STEPS = 600


def test_a_short_run_on_six_synthetic_cities_lifts_held_out_cities_recall(tmp_path):
    assert not {VALIDATION_SEED, *HELD_OUT_SEEDS} & set(TRAINING_SEEDS)
    data = tmp_path / "data"
    small = {"pano_height": 256}  # softer crops than the default 512 rows: the setting the recipe was measured at
    train_set = training_cities(data, TRAINING_SEEDS, queries=360, **small)
    val_set = training_city(data, VALIDATION_SEED, panoramas=30, queries=60, **small)
    held_out = [training_city(data, seed, **small) for seed in HELD_OUT_SEEDS]
    assert sum(len(city.queries) for city in held_out) >= 100
    settings = TrainSettings(
        out_dir=tmp_path / "run", input_long_side=SIDE, train_stages=1, lr=2e-4, epochs=4, queries_per_epoch=720,
        max_steps=STEPS, progress=False,
    )  # fmt: skip
    result = train(settings, train_set, val_set)
    assert result.history[-1]["step"] == STEPS
    pretrained, trained = load_model(input_long_side=SIDE), load_model(checkpoint=result.checkpoint)
    stages = pretrained.backbone.stages()
    paths = [r.path for city in held_out for r in (*city.gallery, *city.queries)]
    trunk = CachedTrunk(pretrained, stages[:-1], paths, progress=False)
    before = np.array([recalls(Trainable(pretrained, stages[-1:], trunk), city)["r@1"] for city in held_out])
    trained_head = Trainable(trained, trained.backbone.stages()[-1:], trunk)
    after = np.array([recalls(trained_head, city)["r@1"] for city in held_out])
    print(
        f"held-out R@1 per city {before.round(3)} -> {after.round(3)}; pooled {before.mean():.3f} -> {after.mean():.3f}"
    )
    assert after.mean() >= before.mean() + 0.05, (before, after, result.history)
