"""Global R@1/R@5 at 25 m on held-out synthetic training cities (seeds no run trained on), for the
pretrained model and for training runs' checkpoints, each at its own input size, through the embedder.

Run: .venv/bin/python bench/bench_training.py --data var/train/data --seeds 1002,1003,1004 \\
         --input-long-side 160 --pano-height 256 var/train/best.pt var/train-cosface/best.pt
"""

from __future__ import annotations

import argparse

from vpr.models import load_model
from vpr.training.synthetic_data import training_city
from vpr.training.trainer import served_recalls


def rounded(recalls: dict[str, float]) -> dict[str, float]:
    return {key: round(value, 3) for key, value in recalls.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default="var/train/data")
    parser.add_argument("--seeds", default="1002,1003,1004", help="held-out cities, comma-separated")
    parser.add_argument("--pano-height", type=int, default=512, help="their panoramas' (the CLI's is 512)")
    parser.add_argument("--input-long-side", type=int, default=160, help="the pretrained model's")
    parser.add_argument("checkpoints", nargs="*")
    args = parser.parse_args()
    models = {"pretrained": load_model(input_long_side=args.input_long_side)}
    models.update((checkpoint, load_model(checkpoint=checkpoint)) for checkpoint in args.checkpoints)
    means = dict.fromkeys(models, 0.0)
    seeds = [int(seed) for seed in args.seeds.split(",")]
    for seed in seeds:
        data = training_city(args.data, seed, pano_height=args.pano_height)
        print(f"held-out {data.name}: {len(data.gallery)} gallery crops, {len(data.queries)} queries")
        for name, model in models.items():
            recalls = served_recalls(model, data)
            means[name] += recalls["r@1"] / len(seeds)
            print(f"  {name}: {rounded(recalls)}")
    print("mean R@1 over the held-out cities: " + ", ".join(f"{name} {r:.3f}" for name, r in means.items()))


if __name__ == "__main__":
    main()
