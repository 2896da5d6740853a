"""A learned state-value baseline ``b_i(s)``: the module that writes it and its regression loss.

The advantage and TD estimators (eqs. ``eq_r_info_1``, ``eq_r_end_2``) need value
rollouts from the saved state ``s_T1``, i.e. an env with reset-to-state. Without
it, Lemma ``lem_pg_def`` still allows any baseline that does not depend on the
joint action: ``hat R_i = hat Q_i(s_T1, a_T1) - b_i(s_T1)`` leaves the estimate's
mean unchanged because ``E[b_i(s) grad log Pi(a | s) | s] = b_i(s) grad 1 = 0``
(eq. ``eq_baseline_0``). That identity needs the actions to be drawn from the policy
that is scored, so it holds when the beliefs are exact (and the mean is then
``nabla_i u_i``, Lemma ``lem_unb``). With inexact beliefs agent ``n`` acts with its own
view ``hat theta^n`` while holder ``i`` scores with ``hat theta^i``:
``E_{a_n ~ pi_n(hat theta^n)} grad log pi_n(a_n; hat theta^i) != 0`` for ``n != i``, so
the baseline (like the advantage and TD baselines) changes the mean; the bias vanishes
as the belief errors do (README, "What the estimator estimates").

Two pieces, as in TorchRL's actor-critic losses:

* :class:`LearnedBaseline`, the module: reads agent ``i``'s observation at ``T1`` and
  writes ``(group, "baseline")`` ``= b_i(s_T1)``, detached;
* :class:`LearnedBaselineLoss`, the ``loss_baseline`` term: the regression of ``b`` on
  ``hat Q_i``. Since ``a_T1 ~ Pi(. | s_T1)`` and ``hat Q`` is unbiased for ``Q`` (Lemma
  ``lem_q_unb``), ``E[hat Q_i | s_T1] = V_i(s_T1)``: the target's conditional mean is
  the value function, the variance-minimising baseline among functions of the state
  (up to the score weighting).

**Why the baseline adds no bias: the order.** ``b`` must not depend on this batch's
``a_T1``. :class:`~netpg_torchrl.trainers.NetPGTrainer` therefore (1) writes ``b(s_T1)``
with the parameters and normalisation statistics fitted on *previous* batches,
(2) computes the policy loss from it, and only then (3) fits ``b`` on the batch with
its own optimizer (:func:`fit_baseline`): the fit only affects later iterations.
Replications stay independent in their parameters, statistics and Adam's
per-element state (per replication ``r`` and agent ``i``).

Layout: parameters with batch ``[*R, N]`` (one MLP per replication and agent),
observations ``[*R, *M, N, d]``, output ``(group, "baseline")`` ``[*R, *M, N, 1]``.

*Deprecated:* a :class:`LearnedBaseline` used on its own as the collector's
``postproc`` (netpg-torchrl 0.1) still fits itself there, with its own Adam, and says
so with a ``FutureWarning``; give it to the trainer instead.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictParams
from tensordict.utils import NestedKey
from torch import nn
from torchrl.objectives import LossModule

from netpg_torchrl.modules.features import MLPFeatures
from netpg_torchrl.modules.from_specs import init_mlp_params, make_mlp

__all__ = ["LearnedBaseline", "LearnedBaselineLoss", "fit_baseline"]


class LearnedBaseline(TensorDictModuleBase):
    """``b_i(s) = loc_i + scale_i * g_{phi_i}(obs_i)``; :meth:`forward` writes it, fitting nothing.

    ``loc`` and ``scale`` are running statistics of the regression targets (an
    exponential moving average over batches, per replication and agent, see
    :meth:`update_stats`) so that the network regresses unit-scale residuals
    whatever the reward scale.

    Args:
        n_replications: ``R`` (an int) or the replication shape.
        n_agents: ``N``.
        obs_dim: per-agent observation size ``d``.
        observation_key: the observation saved at ``T1`` (the policy's input key).
        group: where ``q_value`` is read (by the loss) and ``baseline`` written.
        centralized: feed every agent the concatenation of all agents' observations
            (still a function of the state, so still a valid baseline).
        num_cells, activation: the per-agent MLP ``g``.
        lr: step size of the Adam that fits it (:meth:`make_optimizer`).
        n_updates: Adam steps per batch (``0``: never fitted).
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
        self.in_keys = [observation_key]
        self.out_keys = [self.out_key]
        self.centralized = bool(centralized)
        self.lr = float(lr)
        self.n_updates = int(n_updates)
        self.stats_decay = float(stats_decay)
        n_in = obs_dim * n_agents if centralized else obs_dim
        template = make_mlp(n_in, 1, num_cells, activation)
        g = generator if generator is not None else torch.Generator().manual_seed(0)
        params = init_mlp_params(template, (*rep, n_agents), generator=g, last_layer_scale=0.0)
        self.params = TensorDictParams(params)
        self.net = MLPFeatures(template)
        self.register_buffer("loc", torch.zeros(*rep, n_agents, 1))
        self.register_buffer("scale", torch.ones(*rep, n_agents, 1))
        self.register_buffer("n_fits", torch.zeros(rep, dtype=torch.int64))
        self.last_loss: torch.Tensor | None = None
        self._fitted_by_loss = False  # set by LearnedBaselineLoss: forward then never fits
        self._own_optimizer: torch.optim.Optimizer | None = None

    def make_optimizer(self) -> torch.optim.Adam:
        """A fresh Adam over the network's parameters with this baseline's ``lr``."""
        return torch.optim.Adam(self.params.parameters(), lr=self.lr)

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
        """Writes ``(group, "baseline")`` with the current baseline (detached)."""
        batch.set(self.out_key, self.value(self._obs(batch)).detach())
        return batch

    def forward(self, batch: TensorDictBase) -> TensorDictBase:
        """Writes ``(group, "baseline") = b(s_T1)`` (:meth:`annotate`); fits nothing.

        Deprecated path: a baseline that no :class:`LearnedBaselineLoss` owns, used
        as the collector's ``postproc``, then also fits itself on the batch (the
        0.1 behaviour, with its own Adam) and warns.
        """
        self.annotate(batch)
        if not self._fitted_by_loss and self.n_updates > 0:
            warnings.warn(
                "LearnedBaseline fitting itself in forward() (as a collector postproc) is "
                "deprecated and goes away in 0.3: let the trainer fit it, e.g. "
                "NetPGTrainer(..., baseline_loss=LearnedBaselineLoss(baseline)) with the "
                "collector's postproc=None, or in your own loop call baseline(batch), compute "
                "the policy loss, then fit_baseline(LearnedBaselineLoss(baseline), optimizer, "
                "batch).",
                FutureWarning,
                stacklevel=2,
            )
            self.fit(batch)
        return batch

    def fit(self, batch: TensorDictBase) -> torch.Tensor:
        """Deprecated: fits on ``batch`` with an Adam of the module's own (see :func:`fit_baseline`)."""
        if self._own_optimizer is None:
            self._own_optimizer = self.make_optimizer()
        return fit_baseline(_loss_of(self), self._own_optimizer, batch)

    @property
    def optimizer(self) -> torch.optim.Optimizer:
        """The Adam of the deprecated self-fitting path (:meth:`fit`); trainers use their own."""
        if self._own_optimizer is None:
            self._own_optimizer = self.make_optimizer()
        return self._own_optimizer

    @torch.no_grad()
    def update_stats(
        self,
        batch: TensorDictBase,
        *,
        q_key: NestedKey | None = None,
        valid_key: NestedKey = "valid",
    ) -> None:
        """Moves ``loc`` / ``scale`` towards this batch's ``hat Q`` and counts the fit.

        Called once per batch, before the regression steps of :func:`fit_baseline`.
        Only ``valid`` samples count; runs without one keep their statistics.
        """
        rep, n = self.replication_shape, self.n_agents
        q = _target(batch, q_key or self.q_key, rep, n)
        w = _weights(batch, valid_key, rep, q)
        self._update_stats(q, w)
        nr = len(rep)
        self.n_fits += (w.sum((nr, nr + 1, nr + 2)) > 0).to(torch.int64)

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

    def _obs(self, batch: TensorDictBase, key: NestedKey | None = None) -> torch.Tensor:
        key = self.observation_key if key is None else key
        obs = batch.get(key, None)
        if obs is None:
            raise KeyError(
                f"LearnedBaseline needs {key!r} (the observation at T1) in the "
                f"batch; got {sorted(map(str, batch.keys(True, True)))}. Set observation_key=."
            )
        return obs


class LearnedBaselineLoss(LossModule):
    """``loss_baseline``: the regression of a :class:`LearnedBaseline` on ``hat Q_i``.

    Per run, the mean over valid samples and agents of ``(g_phi(obs) - (hat Q - loc) /
    scale)^2`` (the residual the network regresses, in the units of the running
    statistics), summed over runs. The statistics are moved first, once per batch,
    by :meth:`LearnedBaseline.update_stats`; :func:`fit_baseline` does both in the
    right order. The trainer steps this term with its own optimizer *after* the
    policy loss has been computed from the pre-fit baseline (see the module docstring).

    Constructing it marks ``baseline`` as fitted by a loss: its ``forward`` then only
    writes ``b`` (no deprecated self-fitting).

    Args:
        baseline: the :class:`LearnedBaseline` to fit.

    Input keys (defaults from the baseline): ``observation``, ``q_value``, ``valid``
    (optional). Output: ``loss_baseline`` (scalar).
    """

    @dataclass
    class _AcceptedKeys:
        """Keys read by :class:`LearnedBaselineLoss`.

        Attributes:
            observation: agent ``i``'s observation at ``T1``, ``[*R, *M, N, d]``.
            q_value: the regression target ``hat Q_i(s_T1, a_T1)``, ``[*R, *M, N, 1]``.
            valid: False where no state was reached at ``T1`` (left out of the fit).
        """

        observation: NestedKey = ("agents", "observation")
        q_value: NestedKey = ("agents", "q_value")
        valid: NestedKey = "valid"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(self, baseline: LearnedBaseline):
        if not isinstance(baseline, LearnedBaseline):
            raise TypeError(
                f"LearnedBaselineLoss needs a LearnedBaseline; got {type(baseline).__name__}."
            )
        self._in_keys = None
        self._out_keys = None
        super().__init__()
        self.baseline = baseline
        self.set_keys(observation=baseline.observation_key, q_value=baseline.q_key)
        baseline._fitted_by_loss = True

    @property
    def in_keys(self) -> list[NestedKey]:
        if self._in_keys is None:
            k = self.tensor_keys
            self._in_keys = [k.observation, k.q_value, k.valid]
        return self._in_keys

    @in_keys.setter
    def in_keys(self, values) -> None:
        self._in_keys = values

    @property
    def out_keys(self) -> list[NestedKey]:
        if self._out_keys is None:
            self._out_keys = ["loss_baseline"]
        return self._out_keys

    @out_keys.setter
    def out_keys(self, values) -> None:
        self._out_keys = values

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        self._in_keys = None

    def update_stats(self, batch: TensorDictBase) -> None:
        """:meth:`LearnedBaseline.update_stats` with this loss's keys."""
        k = self.tensor_keys
        self.baseline.update_stats(batch, q_key=k.q_value, valid_key=k.valid)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        bl, k = self.baseline, self.tensor_keys
        rep, nr, n = bl.replication_shape, len(bl.replication_shape), bl.n_agents
        obs = bl._obs(tensordict, k.observation)
        obs = obs.reshape(*rep, -1, *obs.shape[-2:])  # [*R, M, N, d]
        q = _target(tensordict, k.q_value, rep, n)
        w = _weights(tensordict, k.valid, rep, q)
        target = (q - bl.loc.unsqueeze(nr)) / bl.scale.unsqueeze(nr)
        count = (w.sum(nr) * n).clamp_min(1.0)  # [*R, 1, 1]
        err = ((bl.normalized_value(obs) - target).pow(2) * w).sum((nr, nr + 1))  # [*R, 1]
        # Each run's mean squared error over its own valid samples and agents, summed
        # over runs (runs are independent: run r's parameters only enter term r).
        # netpg-torchrl 0.1 divided err [*R, 1] by count [*R, 1, 1], which broadcast to
        # [*R, *R, 1]: every run's error was divided by every run's count and summed.
        loss = (err.reshape(rep) / count.reshape(rep)).sum()
        return TensorDict({"loss_baseline": loss}, batch_size=[])


def fit_baseline(
    loss: LearnedBaselineLoss, optimizer: torch.optim.Optimizer, batch: TensorDictBase
) -> torch.Tensor:
    """Fits ``loss.baseline`` on ``batch``: the statistics, then ``n_updates`` optimizer steps.

    Call it only after ``b`` of this batch has been written and used (``b`` adds no
    bias because it never sees the batch it is subtracted from). Does
    nothing when ``n_updates == 0``. Returns ``loss_baseline`` before the steps
    (detached; also stored as ``baseline.last_loss``).
    """
    bl = loss.baseline
    first = torch.zeros(())
    if bl.n_updates == 0:
        return first
    loss.update_stats(batch)
    with torch.enable_grad():
        for step in range(bl.n_updates):
            optimizer.zero_grad(set_to_none=True)
            value = loss(batch)["loss_baseline"]
            value.backward()
            optimizer.step()
            if step == 0:
                first = value.detach()
    bl.last_loss = first
    return first


def _loss_of(baseline: LearnedBaseline) -> LearnedBaselineLoss:
    """A loss on ``baseline`` that leaves its deprecated self-fitting switched on."""
    owned = baseline._fitted_by_loss
    loss = LearnedBaselineLoss(baseline)
    baseline._fitted_by_loss = owned
    return loss


def _target(batch: TensorDictBase, key: NestedKey, rep: torch.Size, n: int) -> torch.Tensor:
    q = batch.get(key, None)
    if q is None:
        raise KeyError(
            f"the learned baseline regresses on {key!r} (hat Q at T1), which the batch lacks; got "
            f"{sorted(map(str, batch.keys(True, True)))}. Collect with TwoHorizonCollector."
        )
    return q.detach().reshape(*rep, -1, n, 1)  # [*R, M, N, 1]


def _weights(
    batch: TensorDictBase, key: NestedKey, rep: torch.Size, q: torch.Tensor
) -> torch.Tensor:
    valid = batch.get(key, None)
    if valid is None:
        return torch.ones(*rep, q.shape[len(rep)], 1, 1, dtype=q.dtype, device=q.device)
    return valid.reshape(*rep, -1, 1, 1).to(q.dtype)  # [*R, M, 1, 1]
