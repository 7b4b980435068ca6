"""Global R@1/R@5 at 25 m on a held-out synthetic training city (a seed no run trained on), for the
pretrained model and for training runs' checkpoints, each at its own input size, through the embedder.

Run: .venv/bin/python bench/bench_training.py --data var/train/data --seed 1002 --input-long-side 160 \\
         var/train/best.pt var/train-cosface/best.pt
"""

from __future__ import annotations

import argparse

import numpy as np

from vpr.embedding import Embedder
from vpr.geo import haversine_m
from vpr.models import load_model
from vpr.training.synthetic_data import training_city
from vpr.training.trainer import RECALL_RADIUS_M


def recall_at(model, data, at=(1, 5)) -> dict[str, float]:
    embedder = Embedder(model)
    gallery = embedder.embed_files([r.path for r in data.gallery])
    queries = embedder.embed_files([r.path for r in data.queries])
    lat = np.array([r.lat for r in data.gallery])
    lng = np.array([r.lng for r in data.gallery])
    hits = dict.fromkeys(at, 0)
    for descriptor, query in zip(queries, data.queries):
        order = np.argsort(((gallery - descriptor) ** 2).sum(axis=1), kind="stable")[: max(at)]
        near = haversine_m(query.lat, query.lng, lat[order], lng[order]) <= RECALL_RADIUS_M
        for n in at:
            hits[n] += bool(near[:n].any())
    return {f"R@{n}": round(hits[n] / len(data.queries), 3) for n in at}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default="var/train/data")
    parser.add_argument("--seed", type=int, default=1002)
    parser.add_argument("--input-long-side", type=int, default=160, help="the pretrained model's")
    parser.add_argument("checkpoints", nargs="*")
    args = parser.parse_args()
    data = training_city(args.data, args.seed)
    print(f"held-out {data.name}: {len(data.gallery)} gallery crops, {len(data.queries)} queries")
    print("pretrained", recall_at(load_model(input_long_side=args.input_long_side), data))
    for checkpoint in args.checkpoints:
        print(checkpoint, recall_at(load_model(checkpoint=checkpoint), data))


if __name__ == "__main__":
    main()
