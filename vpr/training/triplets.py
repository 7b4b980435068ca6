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
import torch.nn.functional as F

from vpr.errors import InputError
from vpr.training.adaptation import DomainHead, fda
from vpr.training.data import NEGATIVE_M, TrainingSet
from vpr.training.loss import triplet_loss
from vpr.training.mining import NegativeMiner

log = logging.getLogger(__name__)


class TripletObjective:
    def __init__(self, settings, trainable, train_set: TrainingSet, rng: np.random.Generator, out: Path):
        self.settings, self.trainable, self.data, self.rng, self.out = settings, trainable, train_set, rng, out
        self.gallery_paths = [r.path for r in train_set.gallery]
        self.query_paths = [r.path for r in train_set.queries]
        self.night = np.array([str(r.extra.get("night", "")).lower() in ("1", "true") for r in train_set.queries])
        if (settings.fda_band or settings.revgrad_weight) and not (self.night.any() and (~self.night).any()):
            raise InputError("FDA and gradient reversal need day and night training queries (a `night` column)")
        self.styled = {}  # training query -> the key of its night-styled copy (FDA)
        if settings.fda_band:
            nights, day = np.flatnonzero(self.night), np.flatnonzero(~self.night)
            trainable.trunk.add(self._night_styled(day, nights), len(day), "FDA night styles")
        self.device = trainable.device
        self.domain = DomainHead(trainable.model.descriptor_dim).to(self.device) if settings.revgrad_weight else None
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

    def _night_styled(self, day: np.ndarray, nights: np.ndarray):
        """Each day query restyled by a random night query (FDA), keyed as its styled copy."""
        trunk = self.trainable.trunk
        for q in day:
            target = trunk.pixels(self.query_paths[int(self.rng.choice(nights))])
            self.styled[int(q)] = f"{self.query_paths[q]}#fda"
            yield self.styled[int(q)], fda(trunk.pixels(self.query_paths[q]), target, self.settings.fda_band)

    def optimizer(self, parameters: list) -> torch.optim.Optimizer:
        optimizer = torch.optim.Adam(parameters, lr=self.settings.lr)
        if self.domain is not None:
            optimizer.add_param_group({"params": list(self.domain.parameters())})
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
            if int(q) in self.styled:
                shifted = trainable([self.styled[int(q)]])[0]
                total = total + settings.fda_weight * triplet_loss(shifted, targets[0], targets[1:], settings.margin)
                views.append(shifted)
                domains.append(1.0)  # night-styled
            if self.domain is not None:
                logits = self.domain(torch.stack(views))
                total = total + settings.revgrad_weight * F.binary_cross_entropy_with_logits(
                    logits, torch.tensor(domains, device=self.device)
                )
        self.since_refresh += len(batch)
        return total / len(batch)

    def state(self) -> dict:
        return {
            "miner_rng": self.miner.rng.bit_generator.state,
            "previous": self.miner.previous,
            "domain": self.domain.state_dict() if self.domain is not None else None,
        }

    def load(self, state: dict) -> None:
        self.miner.rng.bit_generator.state = state["miner_rng"]
        self.miner.previous = state["previous"]
        if self.domain is not None and state.get("domain"):
            self.domain.load_state_dict(state["domain"])
