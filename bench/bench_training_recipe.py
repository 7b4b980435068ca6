"""Held-out R@1 of the training acceptance test's recipe, by method and with or without day -> night
adaptation: each variant trains on the same six synthetic cities and is measured, as the test measures,
on the three held-out cities beside the pretrained model, through one cache of the frozen stages.

Run: .venv/bin/python bench/bench_training_recipe.py [--data var/bench/training-recipe] \\
         triplet triplet+adapted cosface cosface+adapted

The data and the held-out measurement are tests/library/test_training_gain.py's (six cities of 360
queries, panoramas of 256 rows, validated on city 1001, held out 1002-1004, input 160, the 1x1 head and
GeM trained). "triplet" is its run (Adam at 2e-4, 600 steps of 4 queries); "cosface" is README
"Training"'s CosFace setting (25 m cells, 90° bins, N = 2, L = 2, SGD, 16 epochs); "+adapted" adds FDA
(L = 0.05, λs = 1) and gradient reversal (λd = 0.1).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "library"))
from test_training_gain import HELD_OUT_SEEDS, SIDE, STEPS, TRAINING_SEEDS, VALIDATION_SEED  # noqa: E402

from vpr.models import load_model  # noqa: E402
from vpr.training import TrainSettings, train  # noqa: E402
from vpr.training.synthetic_data import training_cities, training_city  # noqa: E402
from vpr.training.trainer import CachedTrunk, Trainable, recalls  # noqa: E402

METHODS = {
    "triplet": {"lr": 2e-4, "epochs": 4, "queries_per_epoch": 720, "max_steps": STEPS},
    "cosface": {
        "method": "cosface", "epochs": 16, "cell_m": 25.0, "heading_bin_deg": 90.0, "group_gap": 2, "heading_gap": 2,
    },
}  # fmt: skip
ADAPTED = {"fda_band": 0.05, "fda_weight": 1.0, "revgrad_weight": 0.1}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=Path("var/bench/training-recipe"))
    parser.add_argument("variants", nargs="+", help="method, or method+adapted: " + ", ".join(METHODS))
    args = parser.parse_args()
    for variant in args.variants:
        if variant.removesuffix("+adapted") not in METHODS:
            parser.error(f"unknown variant {variant!r}")
    small = {"pano_height": 256}
    train_set = training_cities(args.data, TRAINING_SEEDS, queries=360, **small)
    val_set = training_city(args.data, VALIDATION_SEED, panoramas=30, queries=60, **small)
    held_out = [training_city(args.data, seed, **small) for seed in HELD_OUT_SEEDS]
    pretrained = load_model(input_long_side=SIDE)
    stages = pretrained.backbone.stages()
    paths = [r.path for city in held_out for r in (*city.gallery, *city.queries)]
    trunk = CachedTrunk(pretrained, stages[:-1], paths, progress=False)
    before = np.array([recalls(Trainable(pretrained, stages[-1:], trunk), city)["r@1"] for city in held_out])
    print(f"pretrained: held-out R@1 {before.round(3)}, pooled {before.mean():.3f}", flush=True)
    for variant in args.variants:
        method = variant.removesuffix("+adapted")
        options = {**METHODS[method], **(ADAPTED if variant.endswith("+adapted") else {})}
        began = time.monotonic()
        settings = TrainSettings(
            out_dir=args.data / "runs" / variant, input_long_side=SIDE, train_stages=1, progress=False, **options
        )
        result = train(settings, train_set, val_set)
        trained = load_model(checkpoint=result.checkpoint)
        head = Trainable(trained, trained.backbone.stages()[-1:], trunk)
        after = np.array([recalls(head, city)["r@1"] for city in held_out])
        best = max(result.history, key=lambda row: (row["val_r@5"], -row["epoch"]))
        print(
            f"{variant}: validation R@5 {result.history[0]['val_r@5']:.3f} -> {best['val_r@5']:.3f} (epoch "
            f"{best['epoch']} kept); held-out R@1 {after.round(3)}, gain {(after - before).round(3)}, pooled "
            f"{after.mean() - before.mean():+.3f}; {time.monotonic() - began:.0f} s; {result.checkpoint}",
            flush=True,
        )


if __name__ == "__main__":
    main()
