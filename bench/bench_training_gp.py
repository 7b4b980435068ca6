"""Global R@1 on the three Gardens Point pairs (±2 frames, 25 m), for the pretrained model and training
runs' checkpoints, each served as the product serves it: multi-scale (320+512) in ONNX Runtime, through
VPR.build and VPR.evaluate. Training never sees Gardens Point; this is where its effect on real photos
shows.

Run: .venv/bin/python bench/bench_training_gp.py [--data ../shared/data/gardens_point] \\
         [--store var/bench/training_gp] var/train/best.pt ...
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch
from bench_suite import DEFAULT_DATA, gp_conditions

from vpr.api import VPR


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA)
    parser.add_argument("--store", type=Path, default=Path("var/bench/training_gp"))
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("checkpoints", nargs="*", type=Path)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    models = {"pretrained": None, **{str(path): path for path in args.checkpoints}}
    rows = {name: [] for name in models}
    conditions = gp_conditions(args.data, degraded=False)
    for index, (name, checkpoint) in enumerate(models.items()):
        # one store per model: a gallery is bound to the model that embedded it
        api = VPR(args.store / f"model-{index}", checkpoint=checkpoint, progress=False, engine="onnxruntime")
        for condition in conditions:
            condition.build(api)
            report = api.evaluate(condition.queries_csv, city=condition.city)
            rows[name].append(report["recall"]["R@1"])
            print(f"{name} {condition.name}: R@1 {rows[name][-1]:.3f}", flush=True)
    print("| model | " + " | ".join(c.name.removeprefix("gp ") for c in conditions) + " |")
    print("|---|" + "---|" * len(conditions))
    for name, values in rows.items():
        print(f"| {name} | " + " | ".join(f"{v:.3f}" for v in values) + " |")


if __name__ == "__main__":
    main()
