"""The triplet objective of `vpr train` (method "triplet"): NetVLAD's weakly supervised ranking loss with
hard-negative mining, and the day -> night adaptation that rides on it (vpr.training.adaptation).

Per query (those with a potential positive within 10 m and a negative beyond 25 m; the rest are skipped
and counted): the best potential positive by the current model, and the hard negatives of
vpr.training.mining, whose descriptor cache is refreshed every `cache_refresh` queries. The loss is
vpr.training.loss.triplet_loss, averaged over `batch_size` queries per Adam step, weighted λm. With
`fda_band`, each day query restyled by a random night query's low-frequency amplitude (cached like the
others) adds its triplet against the same positive and negatives, weighted λs; with `revgrad_weight` (λd),
a day/night classifier on the queries' descriptors behind gradient reversal.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import torch

from vpr.errors import InputError
from vpr.training.adaptation import DayNight, is_night
from vpr.training.data import NEGATIVE_M, TrainingSet
from vpr.training.loss import triplet_loss
from vpr.training.mining import NegativeMiner

log = logging.getLogger(__name__)


class TripletObjective:
    def __init__(self, settings, trainable, train_set: TrainingSet, rng: np.random.Generator, out: Path):
        self.settings, self.trainable, self.data, self.rng, self.out = settings, trainable, train_set, rng, out
        self.gallery_paths = [r.path for r in train_set.gallery]
        self.query_paths = [r.path for r in train_set.queries]
        self.night = np.array([is_night(r) for r in train_set.queries])
        # the day queries' night-styled copies and the day/night head
        self.adaptation = DayNight(settings, trainable, self.query_paths, self.night, np.flatnonzero(~self.night), rng)
        self.device = trainable.device
        self.miner = NegativeMiner(settings.negatives_pool, settings.hard_negatives, settings.seed)
        self.usable = train_set.trainable
        self.skipped = len(train_set.queries) - len(self.usable)
        if not len(self.usable):
            raise InputError(f"no training query has a gallery image within 10 m and one beyond {NEGATIVE_M:g} m")
        if self.skipped:
            log.warning(
                "%d of %d training queries have no potential positive or negative: skipped",
                self.skipped, len(self.query_paths),
            )  # fmt: skip
        self.since_refresh = settings.cache_refresh  # refresh before the first query

    def optimizer(self, parameters: list) -> torch.optim.Optimizer:
        optimizer = torch.optim.Adam(parameters, lr=self.settings.lr)
        if self.adaptation.parameters():
            optimizer.add_param_group({"params": self.adaptation.parameters()})
        return optimizer

    def describe(self) -> dict:
        return {"trainable_queries": len(self.usable)}

    def augmented_paths(self) -> list[str]:
        """The anchors: the queries (the gallery stays as it is served)."""
        return [self.query_paths[q] for q in self.usable]

    def epoch_order(self, epoch: int) -> np.ndarray:
        """This epoch's queries, in a new random order."""
        return self.rng.permutation(self.usable)[: self.settings.queries_per_epoch]

    def loss(self, batch: np.ndarray) -> torch.Tensor:
        settings, trainable, data = self.settings, self.trainable, self.data
        if self.since_refresh >= settings.cache_refresh:
            self.miner.refresh(trainable.descriptors(self.gallery_paths), self.out / "mining-cache.npy")
            self.since_refresh = 0
        total = torch.zeros((), device=self.device)
        for q in batch:
            query = trainable([self.query_paths[q]])[0]
            with torch.no_grad():
                candidates = trainable([self.gallery_paths[i] for i in data.positives[q]])
            best = data.positives[q][int(((candidates - query.detach()) ** 2).sum(dim=1).argmin())]
            hard = self.miner.hard_negatives(int(q), query.detach().float().cpu().numpy(), data.negatives[q])
            targets = trainable([self.gallery_paths[best], *(self.gallery_paths[i] for i in hard)])
            total = total + settings.triplet_weight * triplet_loss(query, targets[0], targets[1:], settings.margin)
            views, domains = [query], [float(self.night[q])]
            if int(q) in self.adaptation.styled:
                shifted = trainable([self.adaptation.styled[int(q)]])[0]
                total = total + settings.fda_weight * triplet_loss(shifted, targets[0], targets[1:], settings.margin)
                views.append(shifted)
                domains.append(1.0)  # night-styled
            total = total + self.adaptation.domain_loss(torch.stack(views), domains)
        self.since_refresh += len(batch)
        return total / len(batch)

    def state(self) -> dict:
        return {
            "miner_rng": self.miner.rng.bit_generator.state,
            "previous": self.miner.previous,
            "domain": self.adaptation.state(),
        }

    def load(self, state: dict) -> None:
        self.miner.rng.bit_generator.state = state["miner_rng"]
        self.miner.previous = state["previous"]
        self.adaptation.load(state.get("domain"))
