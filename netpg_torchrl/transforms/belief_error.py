"""Local belief error of the paper's Fig. ``fig_net_top`` / Lemma ``lemma_local_conv``.

    e = 1 / (N (N - 1)) sum_i sum_{j != i} || theta_j - hat theta^i_j ||

with ``theta_j`` the owner's own copy ``copies[..., j, j]`` and the norm taken over
every parameter entry of owner ``j`` in every leaf (squares summed across leaves,
then one square root). :func:`belief_error_relative` divides it by the owners' mean
parameter norm. Copies use the layout of
:mod:`netpg_torchrl.transforms.consensus` (batch dims ``[*R, N_holder, N_owner]``).
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from netpg_torchrl.functional.metrics import (
    belief_error_from_sq,
    belief_sq_distance,
    own_sq_norm,
    relative_belief_error,
)

__all__ = ["belief_error", "belief_error_relative", "belief_sq_distances"]


def belief_sq_distances(copies: TensorDictBase) -> torch.Tensor:
    """``||theta_j - hat theta^i_j||^2`` summed over all leaves: ``[*R, N_holder, N_owner]``.

    The diagonal is zero by construction.
    """
    if not isinstance(copies, TensorDictBase):
        raise TypeError(f"copies must be a TensorDict, got {type(copies).__name__}.")
    bs = copies.batch_size
    if len(bs) < 2 or bs[-1] != bs[-2]:
        raise ValueError(
            "copies must have batch dims [*R, N_holder, N_owner] with N_holder == N_owner, "
            f"got batch_size {tuple(bs)}."
        )
    b = copies.batch_dims
    total: torch.Tensor | None = None
    # A loop over leaves (parameter tensors), not over agents or replications.
    for leaf in copies.values(include_nested=True, leaves_only=True):
        sq = belief_sq_distance(leaf, b)
        total = sq if total is None else total + sq
    if total is None:
        return torch.zeros(bs, device=copies.device)
    return total


def belief_error(copies: TensorDictBase) -> torch.Tensor:
    """Average belief error ``[*R]`` over the ``N (N - 1)`` holder/owner pairs ``i != j``.

    A detached diagnostic (computed under ``no_grad``: the square root has no
    finite gradient at zero error). Zero when ``N = 1`` (no pairs).
    """
    with torch.no_grad():
        return belief_error_from_sq(belief_sq_distances(copies))


def belief_error_relative(
    copies: TensorDictBase, *, error: torch.Tensor | None = None
) -> torch.Tensor:
    """:func:`belief_error` relative to the owners' parameter scale ``[*R]``.

    ``e / ((1/N) sum_j ||theta_j||)`` with ``||theta_j||`` over every leaf of owner
    ``j`` (:func:`~netpg_torchrl.functional.metrics.relative_belief_error`, which also
    says what a zero scale gives). Comparable across heads of different sizes: a 64x64
    MLP has parameter norms far above a linear head's, so its absolute error is larger
    for the same relative one. ``error``: :func:`belief_error` of ``copies`` if already
    computed (skips recomputing it).
    """
    with torch.no_grad():
        err = belief_error_from_sq(belief_sq_distances(copies)) if error is None else error
        b = copies.batch_dims
        own = None
        for leaf in copies.values(include_nested=True, leaves_only=True):
            sq = own_sq_norm(leaf, b)
            own = sq if own is None else own + sq
        if own is None:
            return err
        return relative_belief_error(err, own)
