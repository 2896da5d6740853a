"""The NetPG loss: eq. ``eq_def_sg`` as a TorchRL :class:`~torchrl.objectives.LossModule`."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule
from torchrl.objectives.utils import _reduce

from netpg_torchrl.collectors.horizons import check_gamma
from netpg_torchrl.collectors.two_horizon import Estimator
from netpg_torchrl.functional.returns import ESTIMATORS, estimate_return, gradient_scale
from netpg_torchrl.functional.score import coupled_holder_score

__all__ = ["NetPGLoss", "estimate_return"]

Reduction = Literal["sum", "mean", "none"]
_REDUCTIONS = ("sum", "mean", "none")


class NetPGLoss(LossModule):
    """Networked policy gradient surrogate (eq. ``eq_def_sg``), one term per run and holder.

    For every replication ``r`` and holder ``i``, the surrogate is

        L_{r,i} = - c * stopgrad(hat R_i) * sum_n log pi_n(a_{n,T1} | s_T1; hat(theta)^i)

    where ``pi_n`` is evaluated with holder ``i``'s copies and gradients reach only
    ``theta_i`` (the diagonal of the copies), so ``-dL_{r,i}/dtheta_i`` is run ``r``'s
    ``hat(nabla)_i u_i``.

    **Reduction.** ``reduction="sum"`` (the default) returns ``loss_netpg = sum_{r,i}
    L_{r,i}``, and that sum is the right one: replications are independent runs, the
    copies of run ``r`` enter only the terms ``L_{r,.}``, and holder ``i``'s
    parameters only ``L_{.,i}`` through the diagonal, so one backward pass puts on
    every ``theta_i`` of every run exactly its own ``hat(nabla)_i u_i``, and an SGD step
    of size ``alpha_t`` on it is eq. ``eq_pg`` for every run at once. ``"mean"`` divides
    that by ``R * N`` (``R`` runs, ``N`` holders): every run's step would shrink by a
    factor that depends on how many *other* runs share the batch. ``"none"`` returns
    the terms ``L_{r,i}``, ``[*R, N]``.

    **Scale.** ``c = 1/(1 - gamma)`` by default (``unbiased_scale=True``; the buffer
    ``scale``, see :func:`~netpg_torchrl.functional.returns.gradient_scale`). The
    paper's eq. ``eq_def_sg`` omits it, but its Lemma ``lem_unb`` shows
    ``E[hat R sum_n grad log pi] = (1 - gamma) grad u`` because ``s_T1`` is drawn from
    the normalised discounted occupancy. With ``c = 1/(1-gamma)``, ``hat(nabla)_i u_i``
    is an unbiased estimate of ``nabla_i u_i`` (eq. ``eq_gradient``) *when the beliefs
    are exact* (``hat(theta)^i = theta``, the lemma's assumption). With inexact
    beliefs it is biased for ``nabla_i u_i``, and it is not the gradient of the value
    holder ``i`` believes in either: actions are drawn with every agent's own view
    (agent ``n`` acts with ``hat(theta)^n``) and scored with holder ``i``'s view, so the
    baselines of the advantage and TD estimators no longer cancel and q and
    advantage/TD estimate different vectors. Its mean is then
    ``c E_{s ~ d_b, a ~ pi_b}[R_i sum_n grad log pi_n(a_n | s; hat(theta)^i)]`` with the
    behaviour policy ``pi_b`` (tested in ``tests/test_inexact_beliefs.py``); the bias
    vanishes as the belief errors do. ``unbiased_scale=False`` gives the literal eq. ``eq_def_sg`` (equivalent to
    step sizes ``(1-gamma) alpha_t``).

    Args:
        policy: a :class:`~netpg_torchrl.modules.CoupledPolicy` (anything with
            ``holder_log_prob_sum(td) -> [*R, *M, N]`` and ``in_keys``).
        estimator: ``"q"``, ``"advantage"`` or ``"td"``.
        gamma: discount factor in ``(0, 1)``.
        unbiased_scale: ``c = 1/(1-gamma)`` (``True``) or ``1``.
        subtract_baseline: also subtract ``stopgrad(b_i(s_T1))`` read from the
            ``baseline`` key (``[*R, N, 1]``), e.g. written by
            :class:`~netpg_torchrl.objectives.learned_baseline.LearnedBaseline`. Lemma
            ``lem_pg_def`` allows any ``b_i`` that does not depend on the joint action;
            the caller must make sure ``b`` was computed without this batch's ``a_T1``
            (the trainer evaluates the learned baseline before fitting it on the batch).
        group: the agent group of the input keys (``"agents"`` by default; e.g.
            ``"agent"`` for PettingZoo's ``agent_0..`` names). Shortcut for
            ``set_keys`` on every ``("agents", ...)`` key.
        reduction: ``"sum"`` (default), ``"mean"`` or ``"none"``, see above.
        replication_dims: how many leading batch dims of the input index runs
            (``len(R)``). Default: what the policy declares (``policy.replication_dims``,
            i.e. the copies' ``[*R, N, N]``); for a policy that declares none, every
            batch dim of the input is a run.
        closed_form_score: score a coupled :class:`~netpg_torchrl.modules.CoupledCategoricalHead`
            in closed form (:func:`_holder_log_prob_sum`: the same value and gradient up to
            float rounding, about 3.7x cheaper for 8 agents; any other policy is scored by its
            own ``holder_log_prob_sum`` either way). Off by default, so that a seeded run stays
            bit-identical to the decentralised runtime's (``tests/test_distributed.py``), which
            scores by autograd; settable after construction (``trainer.loss.closed_form_score =
            True``, as ``examples/finite_mpg_netpg.py`` does).

    Several samples per run: when the input has batch ``[*R, *M]`` with extra dims
    ``M`` after the replication dims ``R`` (env batch ``[*R, *M, L]``), the ``M``
    independent two-horizon samples of a run are *averaged*: the run's gradient is
    the mean of ``|M|`` estimates, and the diagnostics are averaged over ``M`` too.
    With batch ``[*R]`` nothing changes.

    Input keys: :attr:`in_keys` (the policy's inputs and the ``_AcceptedKeys`` this
    estimator reads; see :class:`~netpg_torchrl.collectors.TwoHorizonCollector`).
    Output entries (:attr:`out_keys`): ``loss_netpg`` (scalar, or ``[*R, N]`` with
    ``reduction="none"``) and the detached diagnostics ``reward_estimate`` ``[*R]``
    (mean over agents of ``hat Q``) and ``return_estimate`` ``[*R]`` (mean ``hat R``).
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
        reduction: Reduction | None = None,
        replication_dims: int | None = None,
        closed_form_score: bool = False,
    ):
        if not callable(getattr(policy, "holder_log_prob_sum", None)):
            raise TypeError(
                f"NetPGLoss(policy={type(policy).__name__}) needs a policy with a method "
                "holder_log_prob_sum(td) -> [*R, *M, N] (every holder's sum_n log pi_n(a_n) "
                "under its own beliefs), which it lacks: pass a "
                "netpg_torchrl.modules.CoupledPolicy, e.g. make_coupled_policy(env, ...) or "
                "CoupledPolicy(CoupledCategoricalHead(copies, ...))."
            )
        if estimator not in ESTIMATORS:
            raise ValueError(f"estimator={estimator!r} is not one of {ESTIMATORS}.")
        reduction = "sum" if reduction is None else reduction
        if reduction not in _REDUCTIONS:
            raise ValueError(
                f"reduction={reduction!r} is not one of {_REDUCTIONS}; 'sum' (the default) gives "
                "every run its own gradient."
            )
        if replication_dims is None:
            replication_dims = getattr(policy, "replication_dims", None)
        if replication_dims is not None and (
            not isinstance(replication_dims, int) or replication_dims < 0
        ):
            raise ValueError(
                f"replication_dims={replication_dims!r} must be an int >= 0 (the number of "
                "leading batch dims that index runs) or None (ask the policy)."
            )
        self._in_keys = None
        self._out_keys = None
        super().__init__()
        self.policy = policy
        self.estimator = estimator
        self.gamma = check_gamma(gamma)
        # float64, so that c * hat R rounds as the Python float it replaces did
        # (a 0-dim tensor is cast to hat R's dtype inside the product).
        self.register_buffer(
            "scale", torch.tensor(gradient_scale(self.gamma, unbiased_scale), dtype=torch.float64)
        )
        self.subtract_baseline = bool(subtract_baseline)
        self.closed_form_score = bool(closed_form_score)
        self.reduction = reduction
        self.replication_dims = None if replication_dims is None else int(replication_dims)
        if group is not None:
            defaults = self._AcceptedKeys()
            self.set_keys(
                **{
                    name: (group, *value[1:])
                    for name, value in vars(defaults).items()
                    if isinstance(value, tuple) and value[0] == "agents"
                }
            )

    def _set_in_keys(self) -> None:
        keys = self.tensor_keys
        needed = {
            "q": [keys.q_value],
            "advantage": [keys.q_value, keys.value],
            "td": [keys.q_value, keys.value, keys.reward_T1, keys.next_value],
        }[self.estimator]
        if self.subtract_baseline:
            needed.append(keys.baseline)
        policy_keys = list(getattr(self.policy, "in_keys", []))
        self._in_keys = list(dict.fromkeys([*policy_keys, keys.action, *needed, keys.valid]))

    @property
    def in_keys(self) -> list[NestedKey]:
        """The keys :meth:`forward` reads (``valid`` is optional)."""
        if self._in_keys is None:
            self._set_in_keys()
        return self._in_keys

    @in_keys.setter
    def in_keys(self, values) -> None:
        self._in_keys = values

    @property
    def out_keys(self) -> list[NestedKey]:
        """The entries of :meth:`forward`'s output."""
        if self._out_keys is None:
            self._out_keys = ["loss_netpg", "reward_estimate", "return_estimate"]
        return self._out_keys

    @out_keys.setter
    def out_keys(self, values) -> None:
        self._out_keys = values

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        # no value estimator: the collector's rollouts are the estimates; refresh in_keys
        self._in_keys = None

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        keys = self.tensor_keys
        n_rep = tensordict.batch_dims if self.replication_dims is None else self.replication_dims
        if n_rep > tensordict.batch_dims:
            raise ValueError(
                f"NetPGLoss has replication_dims={n_rep}, but its input has batch "
                f"{tuple(tensordict.batch_size)}: feed it the collector's [*R(, *M)] batch, or "
                "set replication_dims= to the number of leading run dims."
            )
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
        if self.closed_form_score:
            score = _holder_log_prob_sum(self.policy, tensordict)  # [*R, *M, N_h]
        else:
            score = self.policy.holder_log_prob_sum(tensordict)
        valid = tensordict.get(keys.valid, None)
        weight = self.scale * r_hat
        if valid is not None:
            weight = weight * valid.unsqueeze(-1).to(weight.dtype)
        terms = weight * score  # -L of every run, sample and holder: [*R, *M, N_h]
        q = _get(tensordict, keys.q_value).detach()
        q = q.squeeze(-1) if q.ndim > 1 and q.shape[-1] == 1 else q
        reward_estimate, return_estimate = q.mean(-1), r_hat.mean(-1)
        sample_dims = tuple(range(n_rep, tensordict.batch_dims))
        if self.reduction == "none":
            loss = -(terms.mean(sample_dims) if sample_dims else terms)  # [*R, N_h]
        elif self.reduction == "mean":
            loss = -_reduce(terms, "mean")  # the mean over samples is part of it
        else:
            loss = -_reduce(terms, "sum")
            if sample_dims:  # several samples per run: average them (see the class docstring)
                loss = loss / math.prod(tensordict.batch_size[n_rep:])
        if sample_dims:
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


def _holder_log_prob_sum(policy: torch.nn.Module, td: TensorDictBase) -> torch.Tensor:
    """``policy.holder_log_prob_sum(td)``, in closed form for a coupled categorical head.

    For a :class:`~netpg_torchrl.modules.CoupledPolicy` whose head is exactly a coupled
    :class:`~netpg_torchrl.modules.CoupledCategoricalHead` (neither class's method
    overridden), autograd through every holder's view (``[*B, N_h, N_n, K]`` logits whose
    mellowmax is an ``N x N`` log-sum-exp per holder, ``O(N^3 K)`` per sample, forward and
    backward) is replaced by :func:`~netpg_torchrl.functional.score.coupled_holder_score`:
    the value and its derivative in the holders' own features ``x^i_i`` without autograd
    (``O(N^2 K)``), chained through ``x^i_i = f_{theta_i}(obs_i)`` by one backward pass of
    the features alone. Returned as ``value + sum_k g (x^i_i - stopgrad(x^i_i))``: the same
    value (plus exact zeros) and the gradient ``sum_k g_i(k) d x^i_i(k) / d theta_i``, equal
    to autograd's up to float rounding (``tests/test_finite_mpg_fast.py``; 8-agent tabular
    game, 4 runs x 4096 samples: ``benchmarks/results/finite_mpg/fast_loss.py``). Every
    other policy: its own ``holder_log_prob_sum``.
    """
    from netpg_torchrl.modules.beliefs import true_parameters
    from netpg_torchrl.modules.coupled_categorical import CoupledCategoricalHead
    from netpg_torchrl.modules.policy import CoupledPolicy

    head = getattr(policy, "head", None)
    if not (
        type(policy) is CoupledPolicy
        and type(head) is CoupledCategoricalHead
        and head.coupled
        and torch.is_grad_enabled()
    ):
        return policy.holder_log_prob_sum(td)
    obs = policy._observation(td)
    action = td.get(policy.action_key)
    nr = len(head.replication_shape)
    with torch.no_grad():
        x = head.features(head.copies, obs, nr)  # [*R, *L, N_h, N_o, K]
    value, g = coupled_holder_score(x, action)
    own = head.features(true_parameters(head.copies), obs, nr)  # [*R, *L, N, K]: x^i_i
    return value + (g * (own - own.detach())).sum(-1)


def _get(td: TensorDictBase, key: NestedKey) -> torch.Tensor:
    value = td.get(key, None)
    if value is None:
        raise KeyError(
            f"NetPGLoss needs {key!r} in its input; got {sorted(map(str, td.keys(True, True)))}. "
            "Feed it the output of TwoHorizonCollector, or remap with loss.set_keys(...)."
        )
    return value
