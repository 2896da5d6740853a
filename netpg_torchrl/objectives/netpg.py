"""The NetPG loss: eq. ``eq_def_sg`` as a TorchRL :class:`~torchrl.objectives.LossModule`."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from netpg_torchrl.collectors.horizons import check_gamma
from netpg_torchrl.collectors.two_horizon import ESTIMATORS, Estimator
from netpg_torchrl.functional.returns import estimate_return

__all__ = ["NetPGLoss", "estimate_return"]


class NetPGLoss(LossModule):
    """Networked policy gradient surrogate (eq. ``eq_def_sg``), one term per holder.

    For every replication and holder ``i``, the surrogate is

        L_i = - c * stopgrad(hat R_i) * sum_n log pi_n(a_{n,T1} | s_T1; hat(theta)^i)

    where ``pi_n`` is evaluated with holder ``i``'s copies and gradients reach only
    ``theta_i`` (the diagonal of the copies), so ``-dL_i/dtheta_i`` is
    ``hat(nabla)_i u_i``. ``loss_netpg`` is the *sum* over replications and holders:
    replications are independent runs and the copies of replication ``r`` only
    enter term ``r``, so one backward pass yields every run's own gradient (a mean
    would scale each run's step by ``1/R``).

    ``c = 1/(1 - gamma)`` by default (``unbiased_scale=True``). The paper's
    eq. ``eq_def_sg`` omits it, but its Lemma ``lem_unb`` shows
    ``E[hat R sum_n grad log pi] = (1 - gamma) grad u`` because ``s_T1`` is drawn from
    the normalised discounted occupancy; multiplying by ``1/(1-gamma)`` is the
    reading under which ``hat(nabla)_i u_i`` is an unbiased estimate of
    ``nabla_i u_i`` (eq. ``eq_gradient``). Set ``unbiased_scale=False`` for the
    literal eq. ``eq_def_sg`` (equivalent to step sizes ``(1-gamma) alpha_t``).

    Args:
        policy: a :class:`~netpg_torchrl.modules.CoupledPolicy`.
        estimator: ``"q"``, ``"advantage"`` or ``"td"``.
        gamma: discount factor in ``(0, 1)``.
        subtract_baseline: also subtract ``stopgrad(b_i(s_T1))`` read from the
            ``baseline`` key (``[*R, N, 1]``), e.g. written by
            :class:`~netpg_torchrl.objectives.learned_baseline.LearnedBaseline`. Lemma ``lem_pg_def``
            allows any action-independent ``b_i``; the caller must make sure ``b``
            was computed without this batch's ``a_T1`` (the learned baseline is
            evaluated before it is fitted on the batch).
        group: the agent group of the input keys (``"agents"`` by default; e.g.
            ``"agent"`` for PettingZoo's ``agent_0..`` names). Shortcut for
            ``set_keys`` on every ``("agents", ...)`` key.

    Several samples per run: when the input has batch ``[*R, *M]`` with extra dims
    ``M`` after the policy's replication dims ``R`` (env batch ``[*R, *M, L]``), the
    ``M`` independent two-horizon samples of a run are *averaged*: the run's
    gradient is the mean of ``|M|`` unbiased estimates, and the diagnostics are
    averaged over ``M`` too. With batch ``[*R]`` nothing changes.

    Input keys (``_AcceptedKeys``; see :class:`~netpg_torchrl.collectors.TwoHorizonCollector`)
    and output entries: ``loss_netpg`` (scalar) and detached diagnostics
    ``reward_estimate`` ``[*R]`` (mean over agents of ``hat Q``) and ``return_estimate``
    ``[*R]`` (mean ``hat R``).
    """

    @dataclass
    class _AcceptedKeys:
        """Keys read by :class:`NetPGLoss`.

        Attributes:
            action: the joint action at ``T1``, ``[*R, N]``.
            q_value: ``hat Q_i(s_T1, a_T1)``, ``[*R, N, 1]``.
            value: ``hat V_i(s_T1)`` (advantage, TD).
            reward_T1: ``r_i(s_T1, a_T1)`` (TD).
            next_value: ``hat V_i(s_{T1+1})`` (TD).
            valid: False where no state was reached at ``T1``.
            baseline: ``b_i(s_T1)`` (only with ``subtract_baseline=True``), ``[*R, N, 1]``.
        """

        action: NestedKey = ("agents", "action")
        q_value: NestedKey = ("agents", "q_value")
        value: NestedKey = ("agents", "value")
        reward_T1: NestedKey = ("agents", "reward_T1")
        next_value: NestedKey = ("agents", "next_value")
        valid: NestedKey = "valid"
        baseline: NestedKey = ("agents", "baseline")

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(
        self,
        policy: torch.nn.Module,
        *,
        estimator: Estimator = "advantage",
        gamma: float,
        unbiased_scale: bool = True,
        subtract_baseline: bool = False,
        group: str | None = None,
    ):
        if estimator not in ESTIMATORS:
            raise ValueError(f"estimator={estimator!r} is not one of {ESTIMATORS}.")
        super().__init__()
        self.policy = policy
        self.estimator = estimator
        self.gamma = check_gamma(gamma)
        self.scale = 1.0 / (1.0 - self.gamma) if unbiased_scale else 1.0
        self.subtract_baseline = bool(subtract_baseline)
        if group is not None:
            defaults = self._AcceptedKeys()
            self.set_keys(
                **{
                    name: (group, *value[1:])
                    for name, value in vars(defaults).items()
                    if isinstance(value, tuple) and value[0] == "agents"
                }
            )

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        keys = self.tensor_keys
        if getattr(self.policy, "action_key", keys.action) != keys.action:
            tensordict = tensordict.clone(False)
            tensordict.set(self.policy.action_key, tensordict.get(keys.action))
        r_hat = estimate_return(
            self.estimator,
            q_value=_get(tensordict, keys.q_value),
            value=tensordict.get(keys.value, None),
            reward_t1=tensordict.get(keys.reward_T1, None),
            next_value=tensordict.get(keys.next_value, None),
            gamma=self.gamma,
        ).detach()
        if self.subtract_baseline:
            r_hat = r_hat - _get(tensordict, keys.baseline).detach()
        r_hat = r_hat.squeeze(-1) if r_hat.ndim > 1 and r_hat.shape[-1] == 1 else r_hat
        score = self.policy.holder_log_prob_sum(tensordict)  # [*R, N_h]
        valid = tensordict.get(keys.valid, None)
        weight = self.scale * r_hat
        if valid is not None:
            weight = weight * valid.unsqueeze(-1).to(weight.dtype)
        loss = -(weight * score).sum()
        q = _get(tensordict, keys.q_value).detach()
        q = q.squeeze(-1) if q.ndim > 1 and q.shape[-1] == 1 else q
        reward_estimate, return_estimate = q.mean(-1), r_hat.mean(-1)
        copies = getattr(self.policy, "copies", None)
        n_rep = copies.batch_dims - 2 if copies is not None else tensordict.batch_dims
        sample_dims = tuple(range(n_rep, tensordict.batch_dims))
        if sample_dims:  # several samples per run: average them (see the class docstring)
            loss = loss / math.prod(tensordict.batch_size[n_rep:])
            reward_estimate = reward_estimate.mean(sample_dims)
            return_estimate = return_estimate.mean(sample_dims)
        return TensorDict(
            {
                "loss_netpg": loss,
                "reward_estimate": reward_estimate,
                "return_estimate": return_estimate,
            },
            batch_size=[],
        )


def _get(td: TensorDictBase, key: NestedKey) -> torch.Tensor:
    value = td.get(key, None)
    if value is None:
        raise KeyError(
            f"NetPGLoss needs {key!r} in its input; got {sorted(map(str, td.keys(True, True)))}. "
            "Feed it the output of TwoHorizonCollector, or remap with loss.set_keys(...)."
        )
    return value
