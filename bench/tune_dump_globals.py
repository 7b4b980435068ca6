"""Adds full-forward global descriptors at extra long sides to the var/tune dumps (see tune_rerank_gp.py).

.venv/bin/python bench/tune_dump_globals.py 448,512 day_left day_right night_right
"""

import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from tune_rerank_gp import OUT, forward  # noqa: E402

from vpr.images import decode_image  # noqa: E402
from vpr.models import load_model  # noqa: E402
from vpr.rerank import normalize_illumination  # noqa: E402

torch.set_num_threads(1)
model = load_model().eval()
sides = [int(s) for s in sys.argv[1].split(",")]
for name in sys.argv[2:]:
    variant = name.split("-")[1] if "-" in name else None
    data = torch.load(OUT / f"{name}.pt", weights_only=False)
    for side in sides:
        if side in data["global"]:
            continue
        data["global"][side] = torch.stack(
            [
                forward(model, normalize_illumination(decode_image(p).pixels, variant), side, True)[0]
                for p in data["paths"]
            ]
        )
        print(name, side, flush=True)
    torch.save(data, OUT / f"{name}.pt")
