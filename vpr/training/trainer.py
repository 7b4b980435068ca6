"""`vpr train`: fine-tuning a descriptor model by one of two objectives, on the same machinery.

- method "triplet" (vpr.training.triplets): NetVLAD's weakly supervised triplet ranking loss with
  hard-negative mining, Adam, and optionally day -> night adaptation (FDA, gradient reversal).
- methods "cosface" and "arcface" (vpr.training.classification): CosPlace's classification of map cells ×
  heading bins, one group of classes N cells apart per epoch, a margin-based cosine head, SGD. The heads
  serve training alone: the checkpoint is the descriptor model, as a triplet run's is.

The backbone's first stages stay frozen: their output for every image is computed once and cached, and
only the last `train_stages` stages (vpr.models backbones' `stages()`: for Lite0 the 1x1 head, then MBConv
blocks from the last) and the pooling (GeM's p) are trained on those cached maps. That makes a run on the
CPU practical: each step costs the trained stages alone. Batch norm keeps its pretrained statistics (a
batch here is a few images of mixed sizes, too few to estimate them).

Each epoch is validated (R@1 and R@5 at 25 m on the validation set, with the trained model at its input
size), and so is the starting point (epoch 0); the best R@5, the starting point included, is written as a
vpr checkpoint (`best.pt`, which load_model(checkpoint=...) and every
tier's VPR_CHECKPOINT read, its provenance recording data, seed, settings and code commit), with
`metrics.csv`, `metrics.png` and `state.pt` beside it. A run started again in the same folder resumes from
`state.pt`, and its seed makes it deterministic.
"""

from __future__ import annotations

import csv
import dataclasses
import logging
import math
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from vpr.embedding import Embedder
from vpr.errors import InputError
from vpr.geo import haversine_m
from vpr.images import decode_image, resize_long_side
from vpr.models import DEFAULT_MODEL, load_model, save_checkpoint
from vpr.models.checkpoints import read_checkpoint
from vpr.multiscale import DEFAULT_LONG_SIDES
from vpr.training.augment import Augmentation, augment
from vpr.training.classification import ClassificationObjective
from vpr.training.compact import projection_fitted_on
from vpr.training.data import TrainingSet
from vpr.training.hardware import Precision, training_device
from vpr.training.provenance import code_commit
from vpr.training.triplets import TripletObjective

log = logging.getLogger(__name__)
RECALL_RADIUS_M = 25.0
BATCH = 8  # images of one size through the stages at once; larger batches ran slower per image on a CPU


METHODS = ("triplet", "cosface", "arcface")
# What a setting left at None means, by method: the triplet's Adam steps on a few queries (each a dozen
# images), the classification's SGD steps on a batch of images; the margins are CosPlace's (CosFace) and
# ArcFace's own.
METHOD_DEFAULTS = {
    "triplet": {"lr": 1e-4, "batch_size": 4},
    "cosface": {"lr": 1e-3, "batch_size": 32, "class_margin": 0.4},
    "arcface": {"lr": 1e-3, "batch_size": 32, "class_margin": 0.5},
}


@dataclass(frozen=True)
class TrainSettings:
    out_dir: Path
    method: str = "triplet"  # "triplet" (NetVLAD), or "cosface" / "arcface" (CosPlace's classification)
    model: str = DEFAULT_MODEL
    checkpoint: Path | None = None  # start from these weights instead of the model's pretrained ones
    input_long_side: int | None = None  # train (and serve) at this input size instead of the model's
    train_stages: int = 2  # the backbone's last stages trained; the earlier ones are frozen and cached
    epochs: int = 5
    queries_per_epoch: int | None = None  # triplet; None: every trainable query, in a new random order each epoch
    batch_size: int | None = None  # per optimiser step; None: 4 queries (triplet), 32 images (classification)
    lr: float | None = None  # the trained stages'; None: 1e-4 (triplet, Adam), 1e-3 (classification, SGD)
    margin: float = 0.1  # triplet: in squared L2 between unit descriptors
    dropout: float = 0.0  # after pooling (a model option: it changes the config, so the model id)
    # a compact model's projection is refitted after training, on the training images at these scales
    projection_long_sides: tuple[int, ...] = DEFAULT_LONG_SIDES
    negatives_pool: int = 1000
    hard_negatives: int = 10
    cache_refresh: int = 1000  # queries between refreshes of the mining cache
    triplet_weight: float = 1.0  # λm: the untouched triplets (classification: the untouched images)
    # FDA's L (vpr.training.adaptation.fda): 0 = off; each day query (classification: each day image) is
    # also night-styled
    fda_band: float = 0.0
    fda_weight: float = 1.0  # λs: the triplets (classification: the cross-entropy) of the FDA-styled copies
    revgrad_weight: float = 0.0  # λd: the day/night head behind gradient reversal; 0 = off
    # augmented copies of each trained image (the triplets' queries, every image of a classification),
    # cached beside it; each use draws one of them or the original. 0 = off
    augment_copies: int = 0
    augmentation: Augmentation = Augmentation()
    # classification (vpr.training.classification); the grid's defaults are CosPlace's
    cell_m: float = 10.0  # M: square cells of the map, metres
    heading_bin_deg: float = 30.0  # α: heading bins, degrees (a divisor of 360)
    group_gap: int = 5  # N: cells between classes of one group
    heading_gap: int = 2  # L: heading bins between classes of one group that share a cell
    groups: int | None = None  # the largest groups trained, one per epoch in turn; None: all
    min_class_images: int = 2  # smaller classes are not trained (CosPlace: 10, on far denser imagery)
    images_per_epoch: int | None = None  # None: the epoch's group's images once; more: further passes
    class_margin: float | None = None  # m; None: 0.4 (CosFace, cosine), 0.5 (ArcFace, radians)
    class_scale: float = 30.0  # s
    classifier_lr: float = 1e-2  # the heads' (they start random)
    momentum: float = 0.9  # SGD's
    seed: int = 0
    device: str = "auto"  # vpr.training.hardware: the GPU when one is present (mixed precision), else the CPU
    max_steps: int | None = None  # stop after this many optimiser steps in all (a bound for tests)
    progress: bool = True

    def __post_init__(self):
        if self.method not in METHODS:
            raise InputError(f"method must be one of {METHODS}, got {self.method!r}", field="method")
        for name, value in METHOD_DEFAULTS[self.method].items():
            if getattr(self, name) is None:
                object.__setattr__(self, name, value)  # frozen: resolved once, so provenance records the value
        if self.augment_copies < 0:
            raise InputError(f"augment_copies must be >= 0, got {self.augment_copies}", field="augment_copies")
        for name in ("train_stages", "epochs", "batch_size", "negatives_pool", "hard_negatives", "cache_refresh"):
            if getattr(self, name) < 1:
                raise InputError(f"{name} must be >= 1, got {getattr(self, name)}", field=name)
        if not self.lr > 0 or not self.margin > 0:
            raise InputError("lr and margin must be > 0", field="lr")
        if not 0.0 <= self.fda_band <= 0.5:
            raise InputError(f"fda_band must be in [0, 0.5], got {self.fda_band}", field="fda_band")
        for name in ("triplet_weight", "fda_weight", "revgrad_weight"):
            if getattr(self, name) < 0:
                raise InputError(f"{name} must be >= 0, got {getattr(self, name)}", field=name)
        if self.method != "triplet":
            self._check_classification()

    def _check_classification(self):
        if not self.cell_m > 0 or not self.class_scale > 0 or not self.classifier_lr > 0:
            raise InputError("cell_m, class_scale and classifier_lr must be > 0", field="cell_m")
        bins = 360.0 / self.heading_bin_deg if self.heading_bin_deg > 0 else 0.0
        # Bins must tile the circle, and wrap onto the same group pattern, or the last bin and the first
        # (neighbours) could share a group.
        if not (bins >= 1 and bins == round(bins)) or round(bins) % self.heading_gap:
            raise InputError(
                f"heading_bin_deg must divide 360 into a multiple of heading_gap ({self.heading_gap}) bins",
                field="heading_bin_deg",
            )
        for name in ("group_gap", "heading_gap", "min_class_images"):
            if getattr(self, name) < 1:
                raise InputError(f"{name} must be >= 1, got {getattr(self, name)}", field=name)
        if self.groups is not None and self.groups < 1:
            raise InputError(f"groups must be >= 1, got {self.groups}", field="groups")
        if not 0 <= self.class_margin < math.pi / 2 or not 0 <= self.momentum < 1:
            raise InputError("class_margin must be in [0, π/2) and momentum in [0, 1)", field="class_margin")


@dataclass
class TrainResult:
    checkpoint: Path  # the best epoch's weights
    model_id: str
    history: list[dict] = field(default_factory=list)  # one row per epoch (metrics.csv)
    # triplet: training queries without a potential positive or a negative; classification: training
    # images in classes too small to train
    skipped_queries: int = 0


class CachedTrunk:
    """The frozen stages' output map for every image of the sets, float16, keyed by path, and for some
    images their augmented copies' maps."""

    def __init__(self, model, frozen, paths: list[str], progress: bool):
        self.model, self.frozen, self.progress = model, frozen, progress
        self.maps: dict[str, torch.Tensor] = {}
        self.copies: dict[str, list[str]] = {}  # an image's path -> its augmented copies' keys
        unique = sorted(set(paths))
        self.add(((path, self.pixels(path)) for path in unique), len(unique), "caching frozen features")

    def add_copies(self, paths, count: int, augmentation: Augmentation, rng: np.random.Generator):
        unique = sorted(set(paths))

        def copies():
            for path in unique:
                pixels = self.pixels(path)
                self.copies[path] = [f"{path}#aug{k}" for k in range(count)]
                for key in self.copies[path]:
                    yield key, augment(pixels, augmentation, rng)

        self.add(copies(), count * len(unique), "augmenting")

    def pixels(self, path: str) -> np.ndarray:
        """The image as the embedder feeds it: decoded, its long side at the model's input size."""
        return resize_long_side(decode_image(path).pixels, self.model.input_long_side)

    def add(self, images: Iterable[tuple[str, np.ndarray]], total: int, desc: str) -> None:
        """Cache (key, pixels) pairs: images of one size go through the frozen stages together."""
        pending: dict[tuple, list] = {}
        with tqdm(total=total, desc=desc, unit="img", disable=not self.progress) as bar:
            for key, pixels in images:
                batch = pending.setdefault(pixels.shape, [])
                batch.append((key, pixels))
                if len(batch) == BATCH:
                    self._add_batch(pending.pop(pixels.shape))
                    bar.update(BATCH)
            for batch in pending.values():
                self._add_batch(batch)
                bar.update(len(batch))

    @torch.inference_mode()
    def _add_batch(self, batch: list[tuple[str, np.ndarray]]) -> None:
        images = torch.from_numpy(np.stack([pixels.transpose(2, 0, 1) for _, pixels in batch]))
        x = self.model.preprocess(images.to(next(self.model.parameters()).device))
        for _, step in self.frozen:
            x = step(x)
        for (key, _), features in zip(batch, x):
            self.maps[key] = features.to(torch.float16, copy=True)  # its own storage, not a view of the batch

    def __getitem__(self, path: str) -> torch.Tensor:
        return self.maps[path]


class Trainable:
    """The trained stages plus the model's aggregation, over cached maps. While training, an image with
    augmented copies is seen as one of them or itself, drawn afresh each time."""

    def __init__(self, model, stages, trunk: CachedTrunk, rng: np.random.Generator | None = None):
        # `rng` draws among an image's copies; a trunk without copies never draws
        self.model, self.stages, self.trunk = model, stages, trunk
        self.rng = rng if rng is not None else np.random.default_rng()
        self.device = next(model.parameters()).device
        self.augmenting = True

    def view(self, path: str) -> str:
        copies = self.trunk.copies.get(path) if self.augmenting else None
        if not copies:
            return path
        pick = int(self.rng.integers(len(copies) + 1))
        return copies[pick] if pick < len(copies) else path

    def __call__(self, paths: list[str]) -> torch.Tensor:
        maps = [self.trunk[self.view(path)] for path in paths]
        out: list[torch.Tensor | None] = [None] * len(maps)
        by_size: dict[tuple, list[int]] = {}  # maps differ in size between images: each size is a batch
        for i, features in enumerate(maps):
            by_size.setdefault(tuple(features.shape), []).append(i)
        for rows in by_size.values():
            for start in range(0, len(rows), BATCH):
                chunk = rows[start : start + BATCH]
                x = torch.stack([maps[i] for i in chunk]).float()
                for _, step in self.stages:
                    x = step(x)
                for i, descriptor in zip(chunk, self.model.aggregate(x)):
                    out[i] = descriptor
        return torch.stack(out)

    @torch.no_grad()
    def descriptors(self, paths: list[str]) -> np.ndarray:
        """As served: the images themselves, no dropout (and no gradients)."""
        training, augmenting = self.model.dropout.training, self.augmenting
        self.model.dropout.eval()
        self.augmenting = False
        try:
            return self(paths).float().cpu().numpy()
        finally:
            self.model.dropout.train(training)
            self.augmenting = augmenting


def recalls(trainable: Trainable, data: TrainingSet, at=(1, 5)) -> dict[str, float]:
    """R@N at 25 m of `data`'s queries against its gallery, by the current model."""
    gallery = trainable.descriptors([r.path for r in data.gallery])
    return recalls_of(gallery, trainable.descriptors([r.path for r in data.queries]), data, at)


def served_recalls(model, data: TrainingSet, at=(1, 5)) -> dict[str, float]:
    """The same, through the embedder at the model's own input size, as a gallery of it would be served."""
    embedder = Embedder(model)
    gallery = embedder.embed_files([r.path for r in data.gallery])
    return recalls_of(gallery, embedder.embed_files([r.path for r in data.queries]), data, at)


def recalls_of(gallery: np.ndarray, queries: np.ndarray, data: TrainingSet, at=(1, 5)) -> dict[str, float]:
    lat = np.array([r.lat for r in data.gallery])
    lng = np.array([r.lng for r in data.gallery])
    hits = {n: 0 for n in at}
    for q, query in enumerate(data.queries):
        order = np.argsort(((gallery - queries[q]) ** 2).sum(axis=1), kind="stable")[: max(at)]
        near = haversine_m(query.lat, query.lng, lat[order], lng[order]) <= RECALL_RADIUS_M
        for n in at:
            hits[n] += bool(near[:n].any())
    return {f"r@{n}": hits[n] / len(data.queries) for n in at}


def _plot(history: list[dict], path: Path, method: str) -> None:
    import matplotlib  # noqa: PLC0415 - only the report needs it

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    fig, (left, right) = plt.subplots(1, 2, figsize=(9, 3.5), dpi=100)
    epochs = [row["epoch"] for row in history]
    left.plot(epochs[1:], [row["loss"] for row in history[1:]], "o-")
    left.set(xlabel="epoch", ylabel=f"mean {method} loss")
    for key in ("val_r@1", "val_r@5"):
        right.plot(epochs, [row[key] for row in history], "o-", label=key)
    right.set(xlabel="epoch", ylabel="recall at 25 m", ylim=(0, 1))
    right.legend()
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def train(settings: TrainSettings, train_set: TrainingSet, val_set: TrainingSet) -> TrainResult:
    out = Path(settings.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(settings.seed)
    rng = np.random.default_rng(settings.seed)
    overrides = {"input_long_side": settings.input_long_side} if settings.input_long_side else {}
    if settings.dropout:
        overrides["dropout"] = settings.dropout
    device = training_device(settings.device)
    model = load_model(settings.model, settings.checkpoint, **overrides).to(device)
    precision = Precision(device)
    log.info("training on %s%s", device, " in mixed precision" if precision.mixed else "")
    stages = model.backbone.stages()
    if settings.train_stages > len(stages):
        raise InputError(f"train_stages {settings.train_stages} > the backbone's {len(stages)} stages", field="train")
    frozen, trained = stages[: -settings.train_stages], stages[-settings.train_stages :]
    for parameter in model.parameters():
        parameter.requires_grad_(False)
    parameters = [p for module, _ in trained for p in module.parameters()] + list(model.pool.parameters())
    for parameter in parameters:
        parameter.requires_grad_(True)
    model.eval()  # batch norm keeps its statistics; dropout alone trains
    model.dropout.train()

    paths = [r.path for s in (train_set, val_set) for r in (*s.gallery, *s.queries)]
    trunk = CachedTrunk(model, frozen, paths, settings.progress)
    views = np.random.default_rng([settings.seed, 1])  # its own stream: the copies leave `rng`'s draws alone
    trainable = Trainable(model, trained, trunk, views)
    kind = TripletObjective if settings.method == "triplet" else ClassificationObjective
    objective = kind(settings, trainable, train_set, rng, out)
    if settings.augment_copies:
        trunk.add_copies(objective.augmented_paths(), settings.augment_copies, settings.augmentation, views)
    optimizer = objective.optimizer(parameters)

    history: list[dict] = []
    epoch0, step, best_r5 = 0, 0, -1.0
    state_path, best_path = out / "state.pt", out / "best.pt"
    if state_path.exists():  # resume
        state = torch.load(state_path, map_location="cpu", weights_only=False)
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        if state.get("scaler"):  # empty when the run so far had no GPU (or predates mixed precision)
            precision.scaler.load_state_dict(state["scaler"])
        epoch0, step, best_r5, history = state["epoch"], state["step"], state["best_r5"], state["history"]
        rng.bit_generator.state = state["rng"]
        if "views_rng" in state:  # a run from before augmentation had none
            views.bit_generator.state = state["views_rng"]
        objective.load(state)
        log.info("resuming %s after epoch %d", out, epoch0)
    provenance = {
        "data": {"train": train_set.name, "val": val_set.name, **objective.describe()},
        "seed": settings.seed,
        "device": f"{device}{' (mixed precision)' if precision.mixed else ''}",
        "commit": code_commit(),
        "settings": {k: str(v) for k, v in dataclasses.asdict(settings).items()},
        "started_from": str(settings.checkpoint) if settings.checkpoint else f"{settings.model} (pretrained)",
    }
    if not history:  # the starting point, measured the same way, so every run shows what it changed
        history.append(
            {
                "epoch": 0,
                "step": 0,
                "loss": None,
                **{f"val_{k}": v for k, v in recalls(trainable, val_set).items()},
                "seconds": 0.0,
            }
        )
        # The starting point competes too: a run whose epochs never beat it keeps the starting weights.
        best_r5 = history[0]["val_r@5"]
        save_checkpoint(model, best_path, {**provenance, "epoch": 0, "val": history[0]})
    for epoch in range(epoch0 + 1, settings.epochs + 1):
        if settings.max_steps is not None and step >= settings.max_steps:
            break
        started, losses = time.monotonic(), []
        order = objective.epoch_order(epoch)
        batches = range(0, len(order), settings.batch_size)
        for start in tqdm(batches, desc=f"epoch {epoch}", unit="step", disable=not settings.progress):
            optimizer.zero_grad()
            with precision.autocast():
                loss = objective.loss(order[start : start + settings.batch_size])
            precision.step(loss, optimizer)
            losses.append(loss.item())
            step += 1
            if settings.max_steps is not None and step >= settings.max_steps:
                break
        row = {"epoch": epoch, "step": step, "loss": float(np.mean(losses)) if losses else 0.0}
        row.update({f"val_{k}": v for k, v in recalls(trainable, val_set).items()})
        row["seconds"] = round(time.monotonic() - started, 1)
        history.append(row)
        log.info("epoch %d: %s", epoch, row)
        if row["val_r@5"] > best_r5:
            best_r5 = row["val_r@5"]
            save_checkpoint(model, best_path, {**provenance, "epoch": epoch, "val": row})
        torch.save(
            {
                "model": model.state_dict(),
                "optimizer": optimizer.state_dict(),
                "scaler": precision.scaler.state_dict(),
                "epoch": epoch,
                "step": step,
                "best_r5": best_r5,
                "history": history,
                "rng": rng.bit_generator.state,
                "views_rng": views.bit_generator.state,
                **objective.state(),
            },
            state_path,
        )
        with open(out / "metrics.csv", "w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=list(history[0]))
            writer.writeheader()
            writer.writerows(history)
        _plot(history, out / "metrics.png", settings.method)
    if history[-1]["epoch"] and best_r5 == history[0]["val_r@5"]:
        log.warning(
            "no epoch beat the starting point's validation R@5 (%.3f): %s keeps its weights", best_r5, best_path
        )
    trained_model = load_model(checkpoint=best_path)
    if trained_model.projection is not None:
        trained_model = refit_projection(trained_model, train_set, settings.projection_long_sides, best_path)
    return TrainResult(best_path, trained_model.model_id, history, objective.skipped)


def refit_projection(model, train_set: TrainingSet, long_sides, best_path: Path):
    """A compact model's projection (vpr.training.compact) was fitted to the starting weights, and training
    leaves it frozen: fit it again, to the same size and kind, for the trained weights, on the training
    images at the served scales, and write best.pt again, its id now saying the new projection. The
    validation R@5 in the history was measured with the old projection."""
    records = [*train_set.gallery, *train_set.queries]
    config = model.config
    refitted = projection_fitted_on(model, [r.path for r in records], config.projection_dim, config.whiten, long_sides)
    provenance = read_checkpoint(best_path).extra["provenance"]
    provenance["projection_refitted"] = {"on": train_set.name, "images": len(records), "long_sides": list(long_sides)}
    save_checkpoint(refitted, best_path, provenance)
    log.info("refitted the %d-d projection of %s for its trained weights", model.config.projection_dim, best_path)
    return refitted
