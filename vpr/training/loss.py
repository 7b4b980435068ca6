"""The weakly supervised triplet ranking loss of NetVLAD (Arandjelović et al., 2016)."""

from __future__ import annotations

import torch


def triplet_loss(query: torch.Tensor, positive: torch.Tensor, negatives: torch.Tensor, margin: float) -> torch.Tensor:
    """Σₙ max(0, m + ‖q − p‖² − ‖q − nₙ‖²) for one query: `query` (D,), `positive` (D,) its best potential
    positive, `negatives` (K, D) its definite negatives. Squared L2, as the search's distances are."""
    positive_distance = (query - positive).pow(2).sum()
    negative_distances = (query.unsqueeze(0) - negatives).pow(2).sum(dim=1)
    return torch.clamp(margin + positive_distance - negative_distances, min=0).sum()
