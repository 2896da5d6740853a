"""Coupled softmax policies conditioned on belief tensors (eq. ``eq_policy``).

For holder ``h`` (using its copies ``hat(theta)^h``) the logits of agent ``n`` are

    z^h_n(k) = x^h_n(k) - mellowmax_{j != n} x^h_j(k),     x^h_j = f_{hat(theta)^h_j}(obs_j)

with the paper's ``1/(N-1)`` normalisation inside the mellowmax. Agent ``i`` *acts*
with its own view, ``z^i_i``; in the gradient of eq. ``eq_def_sg`` holder ``i``
scores every agent's action with its own view ``z^i_n``. The independent variant
drops the mellowmax term, so ``z_i = x_i`` depends on ``theta_i`` only.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictParams
from torch import nn

from netpg_torchrl.functional.policy import coupled_logits, own_coupled_logits
from netpg_torchrl.modules.beliefs import _check_square, grad_to_diagonal, true_parameters

__all__ = ["CoupledCategoricalHead", "sample_categorical"]


class CoupledCategoricalHead(nn.Module):
    """Logits of every agent's softmax policy from a TensorDict of parameter copies.

    Args:
        copies: parameter copies with batch dims ``[*R, N, N]`` (see
            :mod:`netpg_torchrl.modules.beliefs`). Wrapped in a ``TensorDictParams`` so
            optimisers see its leaves.
        features: the feature map ``f`` (:class:`InventoryLinearFeatures` for the
            paper, :class:`MLPFeatures` for any network).
        coupled: ``False`` gives the paper's independent policies.

    :meth:`act` draws each agent's action and returns its log-probability and logits;
    :meth:`sample` draws the same action alone (the collector's sample-only path);
    :meth:`holder_log_prob_sum` is what the loss scores. The coupling of eq.
    ``eq_policy`` is :func:`~netpg_torchrl.functional.policy.coupled_logits`
    (every holder's view) and :func:`~netpg_torchrl.functional.policy.own_coupled_logits`
    (the acting agent's own view).
    """

    #: what :meth:`act` returns besides ``action`` and ``log_prob`` (the policy writes
    #: each under ``(group, name)`` and declares it in its ``out_keys``)
    extra_outputs: tuple[str, ...] = ("logits",)
    #: what :meth:`distribution_params` returns
    distribution_keys: tuple[str, ...] = ("logits", "probs")

    def __init__(self, copies: TensorDictBase, *, features: nn.Module, coupled: bool = True):
        super().__init__()
        _check_square(copies)
        if not isinstance(copies, TensorDictParams):
            copies = TensorDictParams(copies)
        self.copies = copies
        self.features = features
        self.coupled = bool(coupled)

    @property
    def n_agents(self) -> int:
        return self.copies.batch_size[-1]

    @property
    def replication_shape(self) -> torch.Size:
        return self.copies.batch_size[:-2]

    #: compute the acting logits once per state and gather them per lane where the feature
    #: map allows it (see :meth:`acting_logits`); ``False``: always per lane
    per_state_acting: bool = True

    def acting_logits(self, obs: torch.Tensor) -> torch.Tensor:
        """``z^i_i``: agent ``i``'s logits under its own copies, ``[*R, *L, N, K]``.

        **Per-state path.** With gradients off (the collectors act under
        ``torch.no_grad()``), :attr:`per_state_acting` set, and a feature map whose
        ``state_basis`` finds fewer distinct states than lanes
        (:meth:`MLPFeatures.state_basis`: a tabular head on one-hot states that all
        agents share), the logits are computed for each of the ``d`` states,
        ``[*R, d, N, K]``, and gathered by each lane's state: ``d`` instead of ``L``
        evaluations of eq. ``eq_policy``. The features per state are bit-identical to
        the per-lane ones (see ``state_basis``); the coupling reduces each lane over its
        own agent dim, and torch does not promise that a lane's rounding is independent of
        the batch it sits in, so equality is measured, not guaranteed: ``torch.equal`` to
        the per-lane path in every case tried (CPU, float32; 1000 random shapes at 1 and 2
        threads, ``benchmarks/results/finite_mpg/large_queue_plateau/bitcheck_gather.py``;
        ``tests/test_tabular_acting.py``, including seeded trainer steps with the same
        actions and generator state). Set :attr:`per_state_acting` to ``False`` to
        evaluate every lane. With gradients on, every lane is evaluated (a gather's
        backward would sum the lanes' gradients in another order).
        """
        nr = len(self.replication_shape)
        basis = self._state_basis(obs, nr)
        if basis is None:
            return self._lane_acting_logits(obs, nr)
        states, state = basis
        z = self._lane_acting_logits(states, nr)  # [*R, d, N, K]
        n, k = z.shape[-2:]
        index = state.reshape(*state.shape[:nr], -1, 1, 1).expand(*z.shape[:nr], -1, n, k)
        return z.gather(nr, index).reshape(*state.shape, n, k)

    def _state_basis(self, obs: torch.Tensor, nr: int):
        """``features.state_basis(obs)`` where the per-state path applies, else ``None``."""
        find = getattr(self.features, "state_basis", None)
        if find is None or not self.per_state_acting or torch.is_grad_enabled():
            return None
        if obs.shape[:nr] != self.replication_shape or obs.ndim < nr + 2:
            return None  # the per-lane path raises the shape error
        if obs.shape[-2] != self.n_agents:
            return None
        return find(obs, nr)

    def _lane_acting_logits(self, obs: torch.Tensor, nr: int) -> torch.Tensor:
        """:meth:`acting_logits` evaluated on every lane of ``obs``."""
        if not self.coupled:
            return self.features(true_parameters(self.copies), obs, nr)
        x = self.features(self.copies, obs, nr)  # [*R, *L, N_h, N_o, K]
        return own_coupled_logits(x)

    def true_logits(self, obs: torch.Tensor) -> torch.Tensor:
        """``z_n`` with every belief replaced by its owner's ``theta_j``: ``[*R, *L, N, K]``.

        ``z_n = x_n - mellowmax_{j != n} x_j`` with ``x_j = f_{theta_j}(obs_j)`` (eq.
        ``eq_policy`` at exact beliefs): what :meth:`acting_logits` returns for copies
        built with ``make_belief_copies(true_parameters(copies), init="exact")``, computed
        from the ``N`` true parameter sets instead of ``N x N`` copies. Independent
        policies ignore beliefs, so there it equals :meth:`acting_logits`.
        """
        x = self.features(true_parameters(self.copies), obs, len(self.replication_shape))
        return coupled_logits(x, dim=-2) if self.coupled else x

    def distribution_params(
        self, obs: torch.Tensor, *, exact_beliefs: bool = False
    ) -> dict[str, torch.Tensor]:
        """Each agent's softmax policy at ``obs``: ``logits`` and ``probs``, ``[*R, *L, N, K]``.

        ``exact_beliefs=False``: agent ``i``'s own view ``z^i_i`` (:meth:`acting_logits`,
        what :meth:`act` samples from); ``True``: :meth:`true_logits`. Draws no random
        numbers; differentiable (wrap in ``torch.no_grad()`` to only read).
        """
        logits = self.true_logits(obs) if exact_beliefs else self.acting_logits(obs)
        return {"logits": logits, "probs": torch.softmax(logits, dim=-1)}

    @staticmethod
    def torch_distribution(params: dict) -> torch.distributions.Distribution:
        """``Categorical(logits=...)`` over the last dim: batch ``[*R, *L, N]``."""
        return torch.distributions.Categorical(logits=params["logits"], validate_args=False)

    def holder_logits(self, obs: torch.Tensor) -> torch.Tensor:
        """``z^h_n`` for every holder ``h`` and agent ``n``: ``[*R, *L, N_h, N_n, K]``.

        Gradients reach only the holders' own parameters (the diagonal of the
        copies): beliefs are inputs of holder ``h``'s estimate, not its variables.
        """
        x = self.features(grad_to_diagonal(self.copies), obs, len(self.replication_shape))
        return coupled_logits(x, dim=-2) if self.coupled else x

    def holder_log_prob_sum(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """``sum_n log pi_n(a_n | s)`` as holder ``h`` computes it, ``[*R, *L, N_h]``.

        For independent policies ``pi_n`` does not depend on ``theta_h`` for
        ``n != h``, so only ``log pi_h(a_h)`` is computed: same gradient, ``N``
        times less work.
        """
        if not self.coupled:
            logits = self.features(true_parameters(self.copies), obs, len(self.replication_shape))
            return _gather_log_prob(logits, action)
        z = self.holder_logits(obs)  # [*R, *L, N_h, N_n, K]
        a = action.unsqueeze(-2).expand(*z.shape[:-1])
        return _gather_log_prob(z, a).sum(-1)

    def act(
        self, obs: torch.Tensor, generator: torch.Generator | None, deterministic: bool = False
    ) -> dict[str, torch.Tensor]:
        """Each agent's action from its own view; one uniform per agent from ``generator``.

        Returns ``action`` and ``log_prob`` (``[*B, N]`` each) and the acting
        ``logits`` ``z^i_i`` (``[*B, N, K]``); ``deterministic`` takes the mode.
        """
        logits = self.acting_logits(obs)
        action = _draw(logits, generator, deterministic)
        return {"logits": logits, "action": action, "log_prob": _gather_log_prob(logits, action)}

    def sample(
        self, obs: torch.Tensor, generator: torch.Generator | None, deterministic: bool = False
    ) -> torch.Tensor:
        """The ``action`` of :meth:`act` alone, ``[*B, N]``: no log-probability computed.

        Computes the acting logits ``z^i_i`` and one draw, the same operations on the
        same values as :meth:`act`, so for the same ``generator`` state it returns a
        ``torch.equal`` action and leaves ``generator`` in the same state (one uniform
        per agent; none with ``deterministic``). What a collector needs when nothing
        reads the log-probability (:class:`~netpg_torchrl.objectives.NetPGLoss`
        recomputes its scores from ``s_T1``, ``a_T1``).
        """
        return _draw(self.acting_logits(obs), generator, deterministic)


def _draw(
    logits: torch.Tensor, generator: torch.Generator | None, deterministic: bool
) -> torch.Tensor:
    # the one place act() and sample() draw: they stay bit-identical by construction
    return logits.argmax(-1) if deterministic else sample_categorical(logits, generator)


def _gather_log_prob(logits: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    logp = torch.log_softmax(logits, dim=-1)
    return logp.gather(-1, action.unsqueeze(-1)).squeeze(-1)


#: how close the fast CDF of :func:`sample_categorical` may come to the uniform before the
#: draw is redone with ``torch.softmax``'s CDF (see there)
CDF_GUARD = 1e-5


def sample_categorical(logits: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
    """One draw per row by inverse CDF: a single uniform per sample from ``generator``.

    Returns the number of CDF entries below the uniform ``u``, i.e. the first ``k`` with
    ``cdf_k >= u`` (capped at ``K - 1`` for a ``u`` above a CDF that sums to just under
    one). The CDF is that of ``torch.softmax`` over the last dim, kept on purpose: a
    hand-written softmax (``exp`` of the max-shifted logits over their sum) draws ~2.8x
    faster on CPU for small ``K`` (``benchmarks/acting_cost.py``, newsvendor logits
    ``[100, 2, 5, 5]``), but it rounds differently from torch's kernel in a third of the
    entries and changed 4 of 2e7 draws there, after which a seeded run follows another
    trajectory.

    **Fast path, same draws.** For float32 / float64 logits the CDF is first computed on
    the transposed rows (``torch.softmax`` over dim 0 of ``[K, rows]``: another kernel,
    about 5x faster for ``K = 5`` on the CPU, whose values may differ from the last-dim
    kernel's in the last bits). Both are the softmax of the same logits, each entry
    within a few ulps (relative) of the exact value, so the two CDFs differ by less than
    ``1e-6`` (measured at most ``1.2e-7``, 1 ulp of 1.0, on 4e6 rows; ``tests/
    test_pipeline_fast.py``). Where every entry of the fast CDF is more than
    :data:`CDF_GUARD` ``= 1e-5`` from its row's ``u``, each comparison ``cdf_k < u``
    therefore has the same outcome for both and the draw is the one ``torch.softmax``'s
    CDF gives; otherwise (a few percent of the newsvendor's steps, or a NaN / infinite
    entry) the whole batch is redrawn from ``torch.softmax``'s CDF with the same ``u``.
    Either way the draws, and ``generator``'s state, are those of the plain computation.
    """
    u = torch.rand(logits.shape[:-1], generator=generator, device=logits.device, dtype=logits.dtype)
    k = logits.shape[-1]
    if logits.dtype in (torch.float32, torch.float64) and logits.numel():
        rows = logits.reshape(-1, k).t()  # [K, rows]
        d = torch.softmax(rows, 0).cumsum(0) - u.reshape(1, -1)
        if bool((d.abs() > CDF_GUARD).all()):  # False on NaN: then the plain draw
            return (d < 0).sum(0).view(u.shape).clamp_max(k - 1)
    probs = torch.softmax(logits, dim=-1)
    idx = (probs.cumsum(-1) < u.unsqueeze(-1)).sum(-1)
    return idx.clamp_max(k - 1)
