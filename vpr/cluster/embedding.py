"""Images -> descriptors through the embedder replicas, a chunk of images per Embed call.

Chunks are small so that they interleave over the replicas: every chunk is in flight at once (or
`in_flight` of them), and adding replicas speeds a batch up. The gateway and RemoteEmbedder (CLI, Python
API, launcher) both embed through `embed_in_chunks`.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Callable, Sequence

import numpy as np

from vpr.cluster.clients import EmbedderClient, Embedding
from vpr.search import QueryLocalFeatures

CHUNK_IMAGES = 8  # images per Embed call


async def embed_in_chunks(
    client: EmbedderClient,
    images: Sequence[bytes | np.ndarray],
    names: Sequence[str],
    *,
    expected_model_id: str | None = None,
    local_features: bool = False,
    timeout_s: float | None = None,
    in_flight: int | None = None,
    progress: Callable[[int], None] | None = None,
) -> Embedding:
    """One Embedding for all `images` (at least one), in order; `progress(n)` hears of each finished chunk.
    With `local_features`, each query's local features for re-ranking come with its descriptor."""
    if not images:
        raise ValueError("embed_in_chunks needs at least one image")
    limit = asyncio.Semaphore(in_flight) if in_flight else contextlib.nullcontext()
    chunks = [range(start, min(start + CHUNK_IMAGES, len(images))) for start in range(0, len(images), CHUNK_IMAGES)]

    async def one(chunk: range) -> Embedding:
        async with limit:
            part = await client.embed(
                [images[i] for i in chunk],
                [names[i] for i in chunk],
                expected_model_id=expected_model_id,
                timeout_s=timeout_s,
                local_features=local_features,
            )
        if progress:
            progress(len(chunk))
        return part

    parts = await asyncio.gather(*(one(chunk) for chunk in chunks))
    local = (
        QueryLocalFeatures([f for p in parts for f in p.local.features], parts[0].local.settings_id)
        if local_features
        else None
    )
    return Embedding(
        np.concatenate([p.descriptors for p in parts]),
        parts[0].model_id,
        [gps for p in parts for gps in p.exif_gps],
        local,
    )
