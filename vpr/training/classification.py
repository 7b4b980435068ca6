"""The classification alternative to triplets, as CosPlace trains (Berton, Masone & Caputo, "Rethinking
Visual Geo-localization for Large-Scale Applications", CVPR 2022).

Places become classes: the map is cut into square cells of M metres and each image's heading into bins of
α degrees; one class is one (cell east, cell north, heading bin). Neighbouring classes show the same
buildings, so they are never classified against each other: the classes are split into groups by their
cell indices modulo N and their heading bin modulo L, so two classes of one group lie a multiple of N cells
apart on an axis, or share the cell and lie a multiple of L bins apart in heading. Each group has its own
classifier, and an epoch trains one group (the largest first, then in turn).

The classifier is a margin-based cosine head (margin_logits): CosFace (Wang et al., 2018) subtracts the
margin m from the target class's cosine, ArcFace (Deng et al., 2019) adds it to the target's angle; both
scale every logit by s. Only the descriptor is kept: the heads are dropped from the checkpoint.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from vpr.datasets import ImageRecord
from vpr.errors import InputError
from vpr.geo import lat_lng_to_offset
from vpr.training.adaptation import DayNight, is_night

log = logging.getLogger(__name__)
MARGIN_KINDS = ("cosface", "arcface")


def margin_logits(cosine: torch.Tensor, labels: torch.Tensor, kind: str, scale: float, margin: float) -> torch.Tensor:
    """Scaled logits from cosines (B, C) to the class weights, the margin applied to each row's target
    class alone: CosFace s·(cos θ − m), ArcFace s·cos(θ + m); the other classes get s·cos θ."""
    if kind not in MARGIN_KINDS:
        raise InputError(f"margin kind must be one of {MARGIN_KINDS}, got {kind!r}", field="method")
    target = cosine.gather(1, labels[:, None])
    if kind == "cosface":
        adjusted = target - margin
    else:
        sine = (1.0 - target.pow(2)).clamp(min=1e-12).sqrt()  # clamped: sqrt's gradient is infinite at 0
        shifted = target * math.cos(margin) - sine * math.sin(margin)  # cos(θ + m)
        # Past θ = π − m, cos(θ + m) would rise again and reward a worse angle: there, as ArcFace's
        # reference code does, fall back to a CosFace-like penalty that keeps the logit decreasing.
        adjusted = torch.where(target > math.cos(math.pi - margin), shifted, target - margin * math.sin(margin))
    return scale * cosine.scatter(1, labels[:, None], adjusted)


class MarginCosineHead(nn.Module):
    """One group's classifier: a unit weight vector per class, logits by margin_logits."""

    def __init__(self, dim: int, classes: int, kind: str, scale: float, margin: float):
        super().__init__()
        self.kind, self.scale, self.margin = kind, scale, margin
        self.weight = nn.Parameter(torch.empty(classes, dim))
        nn.init.xavier_uniform_(self.weight)

    def forward(self, descriptors: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
        cosine = F.normalize(descriptors, dim=1) @ F.normalize(self.weight, dim=1).T
        return margin_logits(cosine, labels, self.kind, self.scale, self.margin)


@dataclass
class ClassGroups:
    """Which class each image is in and which classes train together."""

    image_class: np.ndarray  # per image: its class index, or -1 when its class has too few images to train
    groups: list[np.ndarray]  # per group, largest first: the class indices (a head's rows, in this order)
    class_keys: list[tuple[int, int, int]]  # per class: (cell east, cell north, heading bin)
    uses_headings: bool

    def group_images(self, group: int) -> tuple[np.ndarray, np.ndarray]:
        """The images of a group's classes and, for each, its row in the group's head."""
        row = {int(c): r for r, c in enumerate(self.groups[group])}
        images = np.flatnonzero([int(c) in row for c in self.image_class])
        return images, np.array([row[int(self.image_class[i])] for i in images], np.int64)


def cell_classes(
    east_m: np.ndarray,
    north_m: np.ndarray,
    heading_deg: np.ndarray | None,
    cell_m: float,
    heading_bin_deg: float,
    group_gap: int,
    heading_gap: int,
    min_class_images: int = 1,
) -> ClassGroups:
    """Classes and groups of images at local east/north metres with headings (None: no headings, so one
    heading bin: a class is a cell, and groups differ by cell alone)."""
    cell_e = np.floor_divide(np.asarray(east_m, float), cell_m).astype(np.int64)
    cell_n = np.floor_divide(np.asarray(north_m, float), cell_m).astype(np.int64)
    if heading_deg is None:
        bins, gap = np.zeros(len(cell_e), np.int64), 1
    else:
        bins = np.floor_divide(np.mod(np.asarray(heading_deg, float), 360.0), heading_bin_deg).astype(np.int64)
        gap = heading_gap
    keys = list(zip(cell_e.tolist(), cell_n.tolist(), bins.tolist()))
    counts: dict[tuple[int, int, int], int] = {}
    for key in keys:
        counts[key] = counts.get(key, 0) + 1
    class_keys = sorted(k for k, n in counts.items() if n >= min_class_images)
    index = {k: c for c, k in enumerate(class_keys)}
    image_class = np.array([index.get(k, -1) for k in keys], np.int64)
    members: dict[tuple[int, int, int], list[int]] = {}
    for c, (e, n, b) in enumerate(class_keys):
        members.setdefault((e % group_gap, n % group_gap, b % gap), []).append(c)
    # largest first (ties by group key, so the order is fixed): a run of few epochs trains the most classes
    ordered = sorted(members.items(), key=lambda item: (-len(item[1]), item[0]))
    groups = [np.array(classes, np.int64) for _, classes in ordered]
    return ClassGroups(image_class, groups, class_keys, heading_deg is not None)


def record_classes(
    records: list[ImageRecord],
    cell_m: float,
    heading_bin_deg: float,
    group_gap: int,
    heading_gap: int,
    min_class_images: int,
) -> ClassGroups:
    """cell_classes of geo-tagged images (local metres about their mean position). Headings are used only
    when every image has one: a set missing some is classed by cell alone (one heading bin), and says so."""
    lat = np.array([r.lat for r in records])
    lng = np.array([r.lng for r in records])
    east, north = lat_lng_to_offset(float(lat.mean()), float(lng.mean()), lat, lng)
    missing = sum(r.heading is None for r in records)
    if missing:
        log.warning("%d of %d training images have no heading: classes are cells alone", missing, len(records))
    headings = None if missing else np.array([r.heading for r in records], float)
    classes = cell_classes(east, north, headings, cell_m, heading_bin_deg, group_gap, heading_gap, min_class_images)
    if not classes.groups:
        raise InputError(
            f"no class of {cell_m:g} m cells and {heading_bin_deg:g}° bins has {min_class_images} training images",
            field="cell_m",
        )
    trained = int((classes.image_class >= 0).sum())
    log.info(
        "%d classes in %d groups; %d of %d images in a class of >= %d",
        len(classes.class_keys), len(classes.groups), trained, len(records), min_class_images,
    )  # fmt: skip
    return classes


class ClassificationObjective:
    """The trainer's objective for methods "cosface" and "arcface": every training image (gallery and
    queries alike: all are geo-tagged) in a class of at least `min_class_images` is classified; epoch e
    trains group (e − 1) mod G of the G largest, `batch_size` images per SGD step, cross-entropy of the
    margin logits."""

    def __init__(self, settings, trainable, train_set, rng: np.random.Generator, out=None):
        # `out`, the run folder, is every objective's argument (the triplets keep their mining cache
        # there); this one writes nothing beyond the trainer's files
        self.settings, self.trainable, self.rng = settings, trainable, rng
        records = [*train_set.gallery, *train_set.queries]
        self.paths = [r.path for r in records]
        self.classes = record_classes(
            records, settings.cell_m, settings.heading_bin_deg, settings.group_gap, settings.heading_gap,
            settings.min_class_images,
        )  # fmt: skip
        self.groups = self.classes.groups[: settings.groups]
        dim, kind = trainable.model.descriptor_dim, settings.method
        self.heads = nn.ModuleList(
            MarginCosineHead(dim, len(g), kind, settings.class_scale, settings.class_margin) for g in self.groups
        ).to(trainable.device)
        self.skipped = int((self.classes.image_class < 0).sum())  # images of classes too small
        # as the triplets adapt their queries: every classified day image gets a night-styled copy of its
        # class, and the head tells the domains apart from every image it sees
        self.night = np.array([is_night(r) for r in records])
        styled = np.flatnonzero((self.classes.image_class >= 0) & ~self.night)
        self.adaptation = DayNight(settings, trainable, self.paths, self.night, styled, rng)
        self.group, self.images, self.rows = 0, np.zeros(0, np.int64), np.zeros(0, np.int64)

    def optimizer(self, parameters: list) -> torch.optim.Optimizer:
        # The heads start random, so they learn at their own (higher) rate; a head not trained this epoch
        # has no gradient, and SGD leaves it and its momentum alone.
        return torch.optim.SGD(
            [
                {"params": parameters},
                {
                    "params": list(self.heads.parameters()) + self.adaptation.parameters(),
                    "lr": self.settings.classifier_lr,
                },
            ],
            lr=self.settings.lr,
            momentum=self.settings.momentum,
        )

    def describe(self) -> dict:
        sizes = [len(g) for g in self.groups]
        return {"classes": sizes, "groups": len(self.groups), "headings": self.classes.uses_headings}

    def augmented_paths(self) -> list[str]:
        """Every classified image: gallery crops and queries alike are members of their class."""
        return [self.paths[i] for i in np.flatnonzero(self.classes.image_class >= 0)]

    def epoch_order(self, epoch: int) -> np.ndarray:
        """This epoch's group's images (positions into it), in a new random order; `images_per_epoch`
        beyond the group's size takes further passes, each in its own order (a group of a small map
        would otherwise train for a step or two per epoch)."""
        self.group = (epoch - 1) % len(self.groups)
        self.images, self.rows = self.classes.group_images(self.group)
        count = self.settings.images_per_epoch or len(self.images)
        passes = -(-count // len(self.images))
        return np.concatenate([self.rng.permutation(len(self.images)) for _ in range(passes)])[:count]

    def loss(self, batch: np.ndarray) -> torch.Tensor:
        """λm × the batch's cross-entropy, + λs × that of its day images' night-styled copies (FDA), + the
        day/night head's loss over both (gradient reversal)."""
        images, settings, head = self.images[batch], self.settings, self.heads[self.group]
        descriptors = self.trainable([self.paths[i] for i in images])
        labels = torch.from_numpy(self.rows[batch]).to(descriptors.device)
        total = settings.triplet_weight * F.cross_entropy(head(descriptors, labels), labels)
        views, night = [descriptors], self.night[images].astype(float).tolist()
        styled = [j for j, i in enumerate(images) if int(i) in self.adaptation.styled]
        if styled:
            shifted = self.trainable([self.adaptation.styled[int(images[j])] for j in styled])
            total = total + settings.fda_weight * F.cross_entropy(head(shifted, labels[styled]), labels[styled])
            views.append(shifted)
            night += [1.0] * len(styled)  # night-styled
        return total + self.adaptation.domain_loss(torch.cat(views), night)

    def state(self) -> dict:
        return {"heads": self.heads.state_dict(), "domain": self.adaptation.state()}

    def load(self, state: dict) -> None:
        self.heads.load_state_dict(state["heads"])
        self.adaptation.load(state.get("domain"))
