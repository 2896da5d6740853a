"""A learned state-value baseline ``b_i(s)`` for envs that cannot be reset to a state.

The advantage and TD estimators (eqs. ``eq_r_info_1``, ``eq_r_end_2``) need value
rollouts from the saved state ``s_T1``, i.e. an env with reset-to-state. Without
it, Lemma ``lem_pg_def`` still allows any baseline that does not depend on the
joint action: ``hat R_i = hat Q_i(s_T1, a_T1) - b_i(s_T1)`` keeps eq. ``eq_gradient``
unbiased because ``E[b_i(s) grad log Pi(a | s) | s] = b_i(s) grad 1 = 0``
(eq. ``eq_baseline_0``).

:class:`LearnedBaseline` fits ``b_i`` by regression of ``hat Q_i`` on agent ``i``'s
observation at ``T1``: since ``a_T1 ~ Pi(. | s_T1)`` and ``hat Q`` is unbiased for
``Q`` (Lemma ``lem_q_unb``), ``E[hat Q_i | s_T1] = V_i(s_T1)``, so the regression
target's conditional mean is the value function, the variance-minimising baseline
among functions of the state (up to the score weighting).

**Why the estimate stays unbiased.** ``b`` must not depend on this batch's
``a_T1``. Used as the collector's ``postproc``, :meth:`LearnedBaseline.forward`
first *writes* ``b(s_T1)`` with the parameters (and normalisation statistics)
fitted on previous batches only, then fits on the batch. The value the loss
subtracts was therefore fixed before the batch's actions were seen; the fit only
affects later iterations. Replications stay independent: parameters, statistics
and Adam's per-element state are separate per replication ``r`` (and agent ``i``),
and the regression loss is a sum over replications.

Layout: parameters with batch ``[*R, N]`` (one MLP per replication and agent),
observations ``[*R, *M, N, d]``, output ``(group, "baseline")`` ``[*R, *M, N, 1]``.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictParams
from tensordict.utils import NestedKey
from torch import nn

from netpg_torchrl.modules.features import MLPFeatures
from netpg_torchrl.modules.from_specs import _mlp, init_mlp_params

__all__ = ["LearnedBaseline"]


class LearnedBaseline(nn.Module):
    """``b_i(s) = loc_i + scale_i * g_{phi_i}(obs_i)``, fitted to ``hat Q_i`` with its own Adam.

    ``loc`` and ``scale`` are running statistics of the targets (an exponential
    moving average over batches, per replication and agent) so that the network
    regresses unit-scale residuals whatever the reward scale; like the network,
    they are updated only *after* the batch's baseline value has been written.

    Args:
        n_replications: ``R`` (an int) or the replication shape.
        n_agents: ``N``.
        obs_dim: per-agent observation size ``d``.
        observation_key: the observation saved at ``T1`` (the policy's input key).
        group: where ``q_value`` is read and ``baseline`` written.
        centralized: feed every agent the concatenation of all agents' observations
            (still a function of the state, so still a valid baseline).
        num_cells, activation: the per-agent MLP ``g``.
        lr: Adam step size.
        n_updates: Adam steps per batch.
        stats_decay: EMA factor of ``loc`` / ``scale``.
        generator: source of the initial weights (default: seed 0). The output
            layer starts at zero, so ``b = loc = 0`` until the first fit.
    """

    def __init__(
        self,
        *,
        n_replications: int | Sequence[int],
        n_agents: int,
        obs_dim: int,
        observation_key: NestedKey = ("agents", "observation"),
        group: str = "agents",
        centralized: bool = False,
        num_cells: Sequence[int] = (64, 64),
        activation: type[nn.Module] = nn.Tanh,
        lr: float = 3e-3,
        n_updates: int = 1,
        stats_decay: float = 0.9,
        generator: torch.Generator | None = None,
    ):
        super().__init__()
        rep = (n_replications,) if isinstance(n_replications, int) else tuple(n_replications)
        if n_updates < 0 or not 0.0 <= stats_decay < 1.0 or not lr > 0:
            raise ValueError(
                f"need n_updates >= 0, 0 <= stats_decay < 1 and lr > 0; got {n_updates}, "
                f"{stats_decay}, {lr}."
            )
        self.replication_shape = torch.Size(rep)
        self.n_agents = int(n_agents)
        self.observation_key = observation_key
        self.group = group
        self.q_key = (group, "q_value")
        self.out_key = (group, "baseline")
        self.centralized = bool(centralized)
        self.n_updates = int(n_updates)
        self.stats_decay = float(stats_decay)
        n_in = obs_dim * n_agents if centralized else obs_dim
        template = _mlp(n_in, 1, num_cells, activation)
        g = generator if generator is not None else torch.Generator().manual_seed(0)
        params = init_mlp_params(template, (*rep, n_agents), generator=g, last_layer_scale=0.0)
        self.params = TensorDictParams(params)
        self.net = MLPFeatures(template)
        self.optimizer = torch.optim.Adam(self.params.parameters(), lr=lr)
        self.register_buffer("loc", torch.zeros(*rep, n_agents, 1))
        self.register_buffer("scale", torch.ones(*rep, n_agents, 1))
        self.register_buffer("n_fits", torch.zeros(rep, dtype=torch.int64))
        self.last_loss: torch.Tensor | None = None

    def _inputs(self, obs: torch.Tensor) -> torch.Tensor:
        if not self.centralized:
            return obs
        joint = obs.flatten(-2)  # [*B, N * d]
        return joint.unsqueeze(-2).expand(*obs.shape[:-2], self.n_agents, joint.shape[-1])

    def _stats_view(self, x: torch.Tensor, n_sample_dims: int) -> torch.Tensor:
        # [*R, N, 1] -> [*R, 1 (per sample dim), N, 1]
        nr = len(self.replication_shape)
        return x.reshape(*x.shape[:nr], *([1] * n_sample_dims), *x.shape[nr:])

    def normalized_value(self, obs: torch.Tensor) -> torch.Tensor:
        """``g_phi(obs)``, ``[*R, *M, N, 1]`` (differentiable in the parameters)."""
        return self.net(self.params, self._inputs(obs), len(self.replication_shape))

    def value(self, obs: torch.Tensor) -> torch.Tensor:
        """``b(s) = loc + scale * g_phi(obs)``, ``[*R, *M, N, 1]``."""
        m = obs.ndim - len(self.replication_shape) - 2
        g = self.normalized_value(obs)
        return self._stats_view(self.loc, m) + self._stats_view(self.scale, m) * g

    @torch.no_grad()
    def annotate(self, batch: TensorDictBase) -> TensorDictBase:
        """Writes ``(group, "baseline")`` with the current (not yet updated) baseline."""
        batch.set(self.out_key, self.value(self._obs(batch)).detach())
        return batch

    def fit(self, batch: TensorDictBase) -> torch.Tensor:
        """Updates ``loc``/``scale`` and takes ``n_updates`` Adam steps on ``batch``.

        Only ``valid`` samples count. Returns the regression loss before the steps
        (detached): per run, the mean over samples and agents; summed over runs.
        """
        rep, nr, n = self.replication_shape, len(self.replication_shape), self.n_agents
        obs = self._obs(batch)
        obs = obs.reshape(*rep, -1, *obs.shape[-2:])  # [*R, M, N, d]
        q = batch.get(self.q_key).detach().reshape(*rep, -1, n, 1)
        valid = batch.get("valid", None)
        if valid is None:
            w = torch.ones(*rep, q.shape[nr], 1, 1, dtype=q.dtype, device=q.device)
        else:
            w = valid.reshape(*rep, -1, 1, 1).to(q.dtype)
        self._update_stats(q, w)
        target = (q - self.loc.unsqueeze(nr)) / self.scale.unsqueeze(nr)
        count = (w.sum(nr) * n).clamp_min(1.0)  # [*R, 1, 1]
        first = torch.zeros(())
        with torch.enable_grad():
            for step in range(self.n_updates):
                self.optimizer.zero_grad(set_to_none=True)
                err = ((self.normalized_value(obs) - target).pow(2) * w).sum((nr, nr + 1))
                loss = (err / count).sum()  # a sum over runs keeps their gradients separate
                loss.backward()
                self.optimizer.step()
                if step == 0:
                    first = loss.detach()
        self.n_fits += (w.sum((nr, nr + 1, nr + 2)) > 0).to(torch.int64)
        self.last_loss = first
        return first

    @torch.no_grad()
    def _update_stats(self, q: torch.Tensor, w: torch.Tensor) -> None:
        """EMA of the targets' mean (``loc``) and root mean square deviation (``scale``).

        ``q`` is ``[*R, M, N, 1]``, ``w`` ``[*R, M, 1, 1]``. A run's first batch sets
        ``loc`` to its mean and ``scale`` to its spread, or to its magnitude when
        it has no spread (one sample per run); runs without a valid sample keep
        their statistics.
        """
        nr = len(self.replication_shape)
        count = w.sum(nr)  # [*R, 1, 1]
        seen = count > 0
        safe = count.clamp_min(1.0)
        mean = (q * w).sum(nr) / safe  # [*R, N, 1]
        spread = torch.sqrt(((q - mean.unsqueeze(nr)) ** 2 * w).sum(nr) / safe)
        drift = ((q - self.loc.unsqueeze(nr)) ** 2 * w).sum(nr) / safe
        d = self.stats_decay
        first = seen & (self.n_fits == 0).reshape(*self.n_fits.shape, 1, 1)
        later = seen & ~first
        init_scale = torch.maximum(spread, mean.abs()).clamp_min(1e-3)
        ema_scale = torch.sqrt(d * self.scale**2 + (1 - d) * drift).clamp_min(1e-3)
        loc = torch.where(first, mean, torch.where(later, d * self.loc + (1 - d) * mean, self.loc))
        scale = torch.where(first, init_scale, torch.where(later, ema_scale, self.scale))
        self.loc.copy_(loc)
        self.scale.copy_(scale)

    def _obs(self, batch: TensorDictBase) -> torch.Tensor:
        obs = batch.get(self.observation_key, None)
        if obs is None:
            raise KeyError(
                f"LearnedBaseline needs {self.observation_key!r} (the observation at T1) in the "
                f"batch; got {sorted(map(str, batch.keys(True, True)))}. Set observation_key=."
            )
        return obs

    def forward(self, batch: TensorDictBase) -> TensorDictBase:
        """Collector ``postproc``: :meth:`annotate` with the old baseline, then :meth:`fit`."""
        self.annotate(batch)
        if self.n_updates > 0:
            self.fit(batch)
        return batch
