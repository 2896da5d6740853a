"""The paper's coupled softmax head, drawing actions from pre-shifted tables (opt-in).

:class:`TableSampledHead` is :class:`~netpg_torchrl.modules.CoupledCategoricalHead` with
the paper's linear features (:class:`~netpg_torchrl.modules.InventoryLinearFeatures`),
whose :meth:`~TableSampledHead.sample` draws every agent's action the way the fused
engine does (:func:`~netpg_torchrl.functional.sampling.sampling_tables` and
:func:`~netpg_torchrl.functional.sampling.sample_actions`): the tables depend only on the
parameter copies, so they are built once per parameter value and reused for every step
until the copies change; a step then costs one ``exp`` per entry, batch-last, instead of
the features, the masked log-sum-exp of eq. ``eq_policy`` and ``torch.softmax``'s CDF.

**What is the same, and what is not.** The actions follow the same policy (agent ``i``'s
own view ``z^i_i`` of eq. ``eq_policy``) up to float rounding of the weights, so every
estimator keeps its expectation: unbiased for the true gradient exactly when it is with
:class:`CoupledCategoricalHead` (with exact beliefs). The draws themselves differ: for
one generator state this head consumes its uniforms in another order (``[N, *R, *L]``)
and compares them with another CDF, so a seeded run follows another trajectory than
with the default head. Scores, log-probabilities and the loss are the parent's.

**When the tables are rebuilt.** The cache key is the ``"theta"`` leaf's identity and
its autograd version counter, which every in-place write through the tensor bumps
(optimizer steps, :meth:`ConsensusTransform.mix_`, ``copy_`` on resume). A write through
``.data`` does not bump it: call :meth:`~TableSampledHead.refresh` after one.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase

from netpg_torchrl.functional.policy import others_index
from netpg_torchrl.functional.sampling import (
    FAST_SPAN,
    SamplingTables,
    sample_actions,
    sampling_tables,
)
from netpg_torchrl.modules.coupled_categorical import CoupledCategoricalHead, _gather_log_prob
from netpg_torchrl.modules.features import InventoryLinearFeatures

__all__ = ["SAMPLERS", "TableSampledHead"]

#: How a newsvendor head draws its actions: ``"softmax"`` (:class:`CoupledCategoricalHead`,
#: the inverse CDF of ``torch.softmax``; the default) or ``"tables"`` (:class:`TableSampledHead`).
SAMPLERS: tuple[str, ...] = ("softmax", "tables")


class TableSampledHead(CoupledCategoricalHead):
    """:class:`CoupledCategoricalHead` on the paper's features, sampling from cached tables.

    Args:
        copies: parameter copies with batch dims ``[*R, N, N]`` and the leaf ``"theta"``
            ``[*R, N, N, K, 2]`` (:func:`~netpg_torchrl.modules.paper_parameters`).
        s_max: an upper bound on every inventory the head will see (the game's
            :attr:`~netpg_torchrl.envs.NewsvendorParams.max_inventory`); the tables keep
            the exponents small for inventories in ``[0, s_max]``, and :meth:`sample`
            raises on an inventory outside it.
        coupled: ``False`` gives the paper's independent policies.

    :meth:`sample` and :meth:`act` draw from the tables (``act`` adds the parent's
    log-probability of the drawn action); everything else is the parent's.
    """

    def __init__(self, copies: TensorDictBase, *, s_max: float, coupled: bool = True):
        super().__init__(copies, features=InventoryLinearFeatures(), coupled=coupled)
        if "theta" not in self.copies.keys() or self.copies.get("theta").ndim != (
            self.copies.batch_dims + 2
        ):
            raise ValueError(
                "TableSampledHead needs the paper's parameter copies: a 'theta' leaf of shape "
                "[*R, N, N, K, 2] (build them with paper_parameters and make_belief_copies)."
            )
        s_max = float(s_max)
        if not (math.isfinite(s_max) and s_max > 0):
            raise ValueError(f"s_max={s_max} must be a finite positive bound on the inventories.")
        self.s_max = s_max
        self._key: tuple | None = None
        self._tables: tuple[SamplingTables, bool] | None = None
        # the others' indices of sample_actions; a buffer, so that .to(device) moves it
        self.register_buffer(
            "_oj", others_index(self.n_agents).to(self.copies.get("theta").device), persistent=False
        )

    def refresh(self) -> None:
        """Forget the cached tables: the next draw rebuilds them from the current copies."""
        self._key = self._tables = None

    def tables(self) -> tuple[SamplingTables, bool]:
        """The tables of the current copies, batch-last over the runs (``[..., R, 1]``), and
        whether the one-exp path is valid for all of them (every span ``<= FAST_SPAN``)."""
        theta = self.copies.get("theta")
        key = (id(theta), theta.data_ptr(), theta._version)
        if key != self._key:
            with torch.no_grad():
                rep = self.replication_shape
                flat = theta.detach().reshape(-1, *theta.shape[len(rep) :])  # [Rf, N, N, K, 2]
                flags = torch.full((flat.shape[0],), self.coupled, device=flat.device)
                t = sampling_tables(flat.permute(1, 2, 3, 4, 0), flags, self.s_max)
                fast = bool(t.span.amax() <= FAST_SPAN)
                lanes = [x.unsqueeze(-1) if x is not None else None for x in t[:4]]
                if not self.coupled:
                    lanes[2] = lanes[3] = None
                self._tables = (SamplingTables(*lanes, t.span), fast)
            self._key = key
        return self._tables

    def sample(
        self, obs: torch.Tensor, generator: torch.Generator | None, deterministic: bool = False
    ) -> torch.Tensor:
        """Each agent's action from its own view, ``[*R, *L, N]``: one uniform per agent and
        lane from ``generator`` (``[N, *R, *L]`` order); ``deterministic`` takes the mode
        (the parent's argmax, no uniforms)."""
        if deterministic:
            return super().sample(obs, generator, deterministic)
        rep, n = self.replication_shape, self.n_agents
        if obs.ndim < len(rep) + 2 or tuple(obs.shape[: len(rep)]) != tuple(rep):
            raise ValueError(
                f"observation ('agents', 'inventory') has shape {tuple(obs.shape)}; expected "
                f"[*replications={tuple(rep)}, *lanes, n_agents={n}, 1]."
            )
        inv = obs[..., 0]  # [*R, *L, N]
        lanes = inv.shape[len(rep) : -1]
        lo, hi = torch.aminmax(inv)
        if float(lo) < 0 or float(hi) > self.s_max:
            raise ValueError(
                f"an inventory of {float(hi) if float(hi) > self.s_max else float(lo)} is outside "
                f"[0, s_max={self.s_max}]: build TableSampledHead with the game's max_inventory."
            )
        tables, fast = self.tables()
        inv_bl = inv.reshape(-1, math.prod(lanes), n).permute(2, 0, 1)  # [N, Rf, Lf]
        u = torch.rand(inv_bl.shape, generator=generator, device=inv.device, dtype=inv.dtype)
        a = sample_actions(inv_bl, u, *tables[:4], self._oj, fast=fast)  # [N, Rf, Lf]
        return a.permute(1, 2, 0).reshape(*inv.shape)

    def act(
        self, obs: torch.Tensor, generator: torch.Generator | None, deterministic: bool = False
    ) -> dict[str, torch.Tensor]:
        """:meth:`sample`'s action, with the acting ``logits`` ``z^i_i`` and its ``log_prob``."""
        action = self.sample(obs, generator, deterministic)
        logits = self.acting_logits(obs)
        return {"logits": logits, "action": action, "log_prob": _gather_log_prob(logits, action)}
