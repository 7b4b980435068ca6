"""The multi-scale descriptor's definition: which scales (DEFAULT_LONG_SIDES), how they combine
(combine_scales) and how its id says so (descriptor_model_id). vpr.embedding.Embedder computes it in the
library; the embedder service runs each scale through its micro-batcher and combines the same way.
Multi-scale changes the descriptors, so the model id says so ("-ms320+512") and a gallery built with it
never mixes with single-scale descriptors.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from vpr.errors import InputError

# The scales chosen on Gardens Point day_left → night_right only, against 320 alone, 320+448 and 320+640
# (bench/bench_gardens_point.py --ablation prints the rows; the README has the dated table), then frozen
# for every other benchmark. The re-ranker's local features (vpr.rerank.MULTI_SCALE_SETTINGS, 512 and
# 320 px) come from these two passes.
DEFAULT_LONG_SIDES = (320, 512)


def parse_long_sides(value) -> tuple[int, ...]:
    """ "320,512" or a sequence of ints -> (320, 512); "" or None -> () (the model's own input size only)."""
    if value is None or value == "" or value == ():
        return ()
    parts = value.split(",") if isinstance(value, str) else list(value)
    try:
        sides = tuple(int(str(part).strip()) for part in parts)
    except ValueError:
        raise InputError(
            f"long sides must be comma-separated pixel counts such as 320,512, got {value!r}", field="long_sides"
        ) from None
    if any(not 32 <= side <= 4096 for side in sides) or len(set(sides)) != len(sides):
        raise InputError(f"long sides must be distinct, each 32 to 4096 pixels, got {value!r}", field="long_sides")
    return sides


def combine_scales(per_scale: np.ndarray) -> np.ndarray:
    """(N, S, D) descriptors of N images at S scales -> (N, D): their L2-normalised sum (= mean). The one
    definition of the multi-scale descriptor: the embedders' batched path and the library both call it."""
    total = np.asarray(per_scale, np.float32).sum(1)
    return (total / np.maximum(np.linalg.norm(total, axis=1, keepdims=True), 1e-12)).astype(np.float32)


def descriptor_model_id(model, long_sides: Sequence[int]) -> str:
    """The id of `model`'s descriptors averaged over `long_sides`: the model's id, plus "-ms320+512" unless
    the scales are just its own input size (one scale at input_long_side is the model's own descriptor,
    whatever the engine). Galleries, shards and embedders compare these ids, so scales never mix."""
    sides = tuple(long_sides) or (model.input_long_side,)
    if sides == (model.input_long_side,):
        return model.model_id
    return f"{model.model_id}-ms{'+'.join(map(str, sides))}"
