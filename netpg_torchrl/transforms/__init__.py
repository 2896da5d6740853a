"""Transforms on parameter copies: consensus (eq. ``eq_local_update``) and belief error."""

from __future__ import annotations

from netpg_torchrl.transforms.belief_error import belief_error, belief_sq_distances
from netpg_torchrl.transforms.consensus import (
    MIXING_MODES,
    ConsensusTransform,
    consensus_mix,
    consensus_mix_sparse,
    consensus_row_mix,
    consensus_td,
    prefer_sparse,
)

__all__ = [
    "MIXING_MODES",
    "ConsensusTransform",
    "belief_error",
    "belief_sq_distances",
    "consensus_mix",
    "consensus_mix_sparse",
    "consensus_row_mix",
    "consensus_td",
    "prefer_sparse",
]
