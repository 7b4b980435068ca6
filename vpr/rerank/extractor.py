"""Local features from the global model's own backbone, and from its global forward passes."""

from __future__ import annotations

import dataclasses
import hashlib
import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from vpr.embedding import Embedder
from vpr.errors import InputError
from vpr.images import decode_image, resize_long_side
from vpr.models import VPRModel
from vpr.rerank.features import LocalFeatures, features_from_map, normalize_illumination
from vpr.rerank.projection import pca_projection
from vpr.rerank.settings import LOCAL_CODE_VERSION, RerankSettings, settings_for


class LocalFeatureExtractor:
    """Local features from a Lite0 VPRModel's intermediate block (the global model's own weights).

    `embedder` is the global descriptor's vpr.embedding.Embedder (a bare VPRModel stands for its own
    single-scale one): its model's backbone's first `block + 1` blocks are reused, not copied, and its
    passes give query local features without a pass of their own. `settings_id` names everything that
    changes the stored features: the model id, the block, the resolution, the keypoint budget and the
    storage type; caches are keyed by it.
    """

    def __init__(self, embedder: Embedder | VPRModel, settings: RerankSettings | None = None):
        self.embedder = embedder if isinstance(embedder, Embedder) else Embedder(embedder)
        model = self.embedder.model
        settings = settings or settings_for(self.embedder.long_sides)
        backbone = model.backbone
        if not hasattr(backbone, "_blocks"):
            raise InputError("local features need a Lite0 backbone (its MBConv blocks)", field="model")
        if not 0 <= settings.block < len(backbone._blocks):
            raise InputError(
                f"block {settings.block} is not in the model's {len(backbone._blocks)} blocks", field="block"
            )
        self.model, self.settings = model, settings
        self.stride = 2
        for b in list(backbone._blocks)[: settings.block + 1]:
            s = b._block_args.stride
            self.stride *= s[0] if isinstance(s, (list, tuple)) else s
        self.channels = backbone._blocks[settings.block]._block_args.output_filters
        self.levels = [LocalFeatureExtractor(self.embedder, level) for level in settings.levels()[1:]]
        payload = json.dumps(
            {"v": LOCAL_CODE_VERSION, "model": model.model_id, **settings.extraction_dict()}, sort_keys=True
        )
        projected = f"-p{settings.projection}" if settings.projection else ""
        self.settings_id = (
            f"b{settings.block}-{settings.long_side}-{settings.max_keypoints or 'all'}{projected}-"
            f"{settings.storage}-{hashlib.sha256(payload.encode()).hexdigest()[:12]}"
        )
        self.projection = pca_projection(settings.projection) if settings.projection else None
        if self.projection is not None and self.projection[1].shape[1] != self.channels:
            raise InputError(
                f"the shipped PCA is of {self.projection[1].shape[1]} channels, block {settings.block} has "
                f"{self.channels}",
                field="projection",
            )
        self.images_extracted = 0

    @property
    def global_sides(self) -> tuple[int, ...]:
        """The long sides of the global descriptor's passes."""
        return self.embedder.long_sides

    @property
    def shares_global_pass(self) -> bool:
        """True when the query's local features can be captured during the global forward pass (one of
        the global descriptor's passes runs at each of the local features' resolutions, and its engine can
        return the block's map: eager torch always, an ONNX export only for the block it outputs)."""
        if not self.embedder.forward.captures(self.settings.block):
            return False
        return all(side in self.global_sides for side in (self.settings.long_side, *self.settings.extra_scales))

    def prepare(self, pixels: np.ndarray, query: bool = False) -> np.ndarray:
        if query:
            pixels = normalize_illumination(pixels, self.settings.illumination)
        return resize_long_side(pixels, self.settings.long_side)

    @torch.inference_mode()
    def feature_maps(self, batch: np.ndarray) -> torch.Tensor:
        """(N, H, W, 3) uint8 at the extraction size -> block activations (N, C, h, w). On a model whose
        passes run in ONNX Runtime (an Embedder whose OnnxForward exports this block), a whole
        pass there, which is faster than eager torch's partial pass to the block (that one pays only where
        the engine is torch)."""
        forward = self.embedder.forward
        if getattr(forward, "local_block", None) == self.settings.block:
            return forward(np.ascontiguousarray(batch), self.settings.block)[1]
        bb = self.model.backbone
        x = self.model.preprocess(torch.from_numpy(np.array(batch, copy=True)).permute(0, 3, 1, 2).contiguous())
        x = bb._swish(bb._bn0(bb._conv_stem(x)))
        for block in list(bb._blocks)[: self.settings.block + 1]:
            x = block(x)
        return x

    def from_map(self, fmap: torch.Tensor, query: bool = False) -> LocalFeatures:
        """A block map -> LocalFeatures; a query's keep every cell at int8 under `full_query` settings."""
        s = self.settings
        if query and s.full_query:
            return features_from_map(fmap, self.stride, None, "int8", s.transform, self.projection)
        return features_from_map(
            fmap, self.stride, s.max_keypoints, s.storage, s.transform, self.projection, s.keypoint_score
        )

    def extract(self, images: Sequence[np.ndarray], query: bool = False) -> list[LocalFeatures]:
        """H×W×3 uint8 images (any sizes) -> LocalFeatures (with their extra scales' levels), one forward
        pass per image shape group and scale."""
        out = self._extract_one_scale(images, query)
        if self.levels:
            per_level = [level._extract_one_scale(images, query) for level in self.levels]
            out = [dataclasses.replace(f, levels=tuple(lv[i] for lv in per_level)) for i, f in enumerate(out)]
        return out

    def _extract_one_scale(self, images: Sequence[np.ndarray], query: bool = False) -> list[LocalFeatures]:
        prepared = [self.prepare(image, query) for image in images]
        out: list[LocalFeatures | None] = [None] * len(prepared)
        groups: dict[tuple, list[int]] = {}
        for i, image in enumerate(prepared):
            groups.setdefault(image.shape, []).append(i)
        for indices in groups.values():
            for start in range(0, len(indices), 8):
                chunk = indices[start : start + 8]
                maps = self.feature_maps(np.stack([prepared[i] for i in chunk]))
                for i, fmap in zip(chunk, maps):
                    out[i] = self.from_map(fmap, query)
                self.images_extracted += len(chunk)
        return out  # type: ignore[return-value]

    def extract_files(self, paths: Sequence[str | Path]) -> list[LocalFeatures]:
        return [self.extract([decode_image(p).pixels])[0] for p in paths]

    @torch.inference_mode()
    def embed_with_local_features(self, images: Sequence[np.ndarray]) -> tuple[np.ndarray, list[LocalFeatures]]:
        """Global descriptors and query local features, the block's output captured by a hook during the
        global pass at each local scale (shares_global_pass): no extra forward pass. The global descriptor
        is the embedder's (multi-scale when it averages several scales). Scales the
        global passes do not cover, and all of them with query illumination normalisation (which must
        not change the global descriptor), take their own partial pass."""
        normalising = self.settings.illumination is not None
        sides = [self.settings.long_side, *self.settings.extra_scales]
        extractors = [self, *self.levels]
        embedder = self.embedder
        capturing = not normalising and embedder.forward.captures(self.settings.block)
        captured_sides = [x for x in sides if x in self.global_sides] if capturing else []
        descriptors, local = [], []
        for image in images:
            d, maps = embedder.embed_image(image, self.settings.block, captured_sides)
            descriptors.append(d.numpy())
            parts = []
            for side, extractor in zip(sides, extractors):
                if side in maps:
                    parts.append(extractor.from_map(maps[side], query=True))
                    extractor.images_extracted += 1
                else:
                    parts.append(extractor._extract_one_scale([image], query=True)[0])
            local.append(dataclasses.replace(parts[0], levels=tuple(parts[1:])))
        return np.stack(descriptors), local
