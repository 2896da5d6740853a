"""The two-horizon episodic collector: Algorithm ``alg_est_PG`` on any TorchRL env.

Per replication ``r`` it draws one ``T1 ~ Geom(1 - gamma)`` and, per rollout lane,
one second-horizon length ``T2 ~ Geom(1 - gamma^{1/2})``; all agents of a
replication share them (the paper's "common random horizons"). The env has batch
dims ``[*R, L]``: lane 0 is the main trajectory, lanes 1 and 2 are the independent
value rollouts the advantage and TD estimators need:

====  ========================  ===========================================================
lane  starts from               sums
====  ========================  ===========================================================
0     ``s_0`` (reset)           ``Q(s_T1, a_T1) = sum_{k=0}^{T2_0} gamma^{k/2} r_{T1+k}`` (eq. ``eq_r_info``)
1     ``s_T1`` (reset-to-state)  ``V(s_T1) = sum_{k=0}^{T2_1} gamma^{k/2} r'_k``, fresh actions
2     ``s_{T1+1}`` (reset-to-state)  ``V(s_{T1+1})``, fresh actions (TD, eq. ``eq_r_end_2``)
====  ========================  ===========================================================

Reading of ``eq_r_info``: the paper writes the sum "from ``T1`` to ``T2``" while
``T2`` is a horizon *length* drawn after ``T1``; we sum ``t = T1 .. T1 + T2``, the
reading under which ``P(T2 >= k) = gamma^{k/2}`` turns the ``gamma^{k/2}`` weights
into ``gamma^k`` in expectation, i.e. the one for which Lemma ``lem_q_unb``
(unbiasedness of ``hat Q`` and ``hat V``) holds.

All lanes step together, each with its own start time, so a replication's value
rollouts run *while* its main trajectory continues: the loop lasts
``max_r (T1 + 1 + max_l T2_l)`` steps, not the sum of the phases.

Output: a TensorDict with batch ``[*R]``:

=================================  =============  ==============================================
key                                shape          meaning
=================================  =============  ==============================================
policy input keys, ``action_key``  as the env     ``s_T1`` and ``a_T1`` (the score-function inputs)
``("agents", "q_value")``          ``[*R, N, 1]`` ``hat Q_i(s_T1, a_T1)``
``("agents", "value")``            ``[*R, N, 1]`` ``hat V_i(s_T1)`` (advantage / TD)
``("agents", "reward_T1")``        ``[*R, N, 1]`` ``r_i(s_T1, a_T1)``
``("agents", "next_value")``       ``[*R, N, 1]`` ``hat V_i(s_{T1+1})`` (TD)
``"T1"``                           ``[*R]``       the first horizon
``"T2"``                           ``[*R, L]``    the second horizons, one per lane
``"valid"``                        ``[*R]``       False if the sample enters no gradient: the main
                                                  lane ended before ``T1``, or (``"drop"``) ``cut``
``"cut"``                          ``[*R]``       truncation cut ``s_T1`` or one of the sample's
                                                  return windows and it could not be continued
``"env_steps"``                    ``[*R]``       env steps spent per replication (all lanes)
=================================  =============  ==============================================

With ``t1_draws = D > 1`` (several independent ``T1`` per main trajectory, see the
class) every entry gets a draw dim after ``[*R]``: ``[*R, D, ...]``, ``"T2"``
``[*R, D, W]`` (``W`` windows per draw).

Termination and truncation (TorchRL's ``terminated`` / ``truncated`` keys) are told
apart. A lane that *terminates* stops accumulating (terminal states are absorbing
with zero reward); a replication whose main lane terminates before ``T1`` has no
sample at ``T1`` and contributes a zero gradient (``valid = False``): the absorbing
terminal state has zero reward and value, so this adds no bias for episodic games.
A *truncated* lane is handled by ``truncation=`` (see
:mod:`netpg_torchrl.collectors.truncation`): by default the time limit is raised
for the rollout (TorchRL ``StepCounter``) or the lane is reset to its own state
(envs with reset-to-state), both exact for time-homogeneous Markov envs, so the
infinite-horizon sums of ``eq_r_info`` stay unbiased; otherwise the cut sample is
dropped (``valid = False``, ``cut = True``; biased by the selection, and warned
about). ``truncation="terminate"`` is the naive treatment (a cut window used as if
complete).

The collector warns (once) when more than 5% of a batch's samples are invalid or
cut, naming the env's time limit.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Literal

import torch
from tensordict import TensorDictBase, is_tensor_collection
from tensordict.utils import NestedKey
from torchrl.envs import EnvBase
from torchrl.envs.utils import step_mdp

from netpg_torchrl.checks import check_int
from netpg_torchrl.collectors.horizons import check_gamma, sample_geometric
from netpg_torchrl.collectors.state import resolve_state_keys
from netpg_torchrl.collectors.truncation import (
    TRUNCATIONS,
    describe_time_limit,
    plan_truncation,
    raised_time_limits,
)
from netpg_torchrl.functional.returns import ESTIMATORS

__all__ = ["TwoHorizonCollector", "Estimator", "lanes_for", "ESTIMATORS", "TRUNCATIONS"]

Estimator = Literal["q", "advantage", "td"]
Truncation = Literal["auto", "continue", "extend", "drop", "terminate"]
_LANES = {"q": 1, "advantage": 2, "td": 3}
#: the collector warns (once) when more of a batch than this is invalid or cut
WARN_FRACTION = 0.05


def lanes_for(estimator: str, t1_draws: int = 1) -> int:
    """How many rollout lanes per replication ``estimator`` needs (env batch ``[*R, L]``).

    With ``t1_draws = D`` first horizons per main trajectory, every draw has its own
    value lane(s): ``1 + D * (lanes_for(estimator) - 1)``.
    """
    if estimator not in _LANES:
        raise ValueError(f"estimator={estimator!r} is not one of {ESTIMATORS}.")
    return 1 + _check_draws(t1_draws) * (_LANES[estimator] - 1)


def _check_draws(t1_draws: int) -> int:
    return check_int("t1_draws", t1_draws, 1, " (1: the paper's single T1 draw)")


class TwoHorizonCollector:
    """Collects one two-horizon sample per replication (Algorithm ``alg_est_PG``).

    Args:
        env: a TorchRL env with batch size ``[*R, lanes_for(estimator)]``. For the
            advantage and TD estimators it must support reset-to-state
            (``_supports_set_state = True``) and name the keys of its Markov state
            in ``state_keys`` (or pass ``state_keys=``); through a ``TransformedEnv``
            those keys must be in the env's ``state_spec`` (see
            :func:`~netpg_torchrl.collectors.state.resolve_state_keys`).
        policy: a :class:`~netpg_torchrl.modules.CoupledPolicy` (or any module
            that writes ``action_key``); it acts for every lane.
        gamma: the discount factor in ``(0, 1)``.
        estimator: ``"q"``, ``"advantage"`` or ``"td"``.
        generator: the source of the horizons ``T1``, ``T2``.
        group: the agent group of the env's keys.
        reward_key: defaults to ``(group, "reward")``. A reward at the root (or under
            another group), shaped ``[*R, L, 1]``, is shared by every agent: it is
            broadcast to ``[*R, L, N, 1]``.
        max_steps: guard against runaway loops.
        postproc: optional ``batch -> batch`` applied to every collected batch (as
            TorchRL collectors' ``postproc``). Not the place for a learned baseline:
            :class:`~netpg_torchrl.trainers.NetPGTrainer` writes and fits it (see
            :mod:`netpg_torchrl.objectives.learned_baseline`).
        truncation: what a time-limit truncation does to a sample, one of
            :data:`~netpg_torchrl.collectors.truncation.TRUNCATIONS` (see
            :mod:`netpg_torchrl.collectors.truncation`). ``"auto"`` (default) lifts
            ``StepCounter`` limits for the rollout and continues other truncated
            lanes from their own state where the env can be reset to a state (both
            exact), else drops the cut samples (``valid = False``, ``cut = True``).
            ``"terminate"`` is the naive, biased treatment.
        t1_draws: ``D`` independent first horizons ``T1^(1..D)`` per main trajectory
            (default 1: the paper's estimator, output unchanged). Each draw reads its
            own ``hat Q`` window ``T1^(j) .. T1^(j) + T2^(j)`` from the *same* main lane
            and has its own value lane(s) restarted at ``s_{T1^(j)}`` (and
            ``s_{T1^(j)+1}``): the env needs ``lanes_for(estimator, D)`` lanes, laid
            out ``[main, V lanes of draws 1..D, TD lanes of draws 1..D]``. The batch
            gets a draw dim, ``[*R, D]``: every draw is an unbiased sample of Lemma
            ``lem_unb``'s estimator (its horizons are independent of the others' and
            it sees the main trajectory only up to its own window), so their mean is
            unbiased too; draws of one run are correlated through the shared
            trajectory. Feed the loss with ``replication_dims = len(R)`` so that it
            averages over the draw dim. ``env_steps`` counts a run's steps once, at
            draw 0 (zeros at the others), so sums over the draw dim are exact.

    Sub-envs that terminate are reset (``env.maybe_reset``, never to a saved state)
    so that envs which refuse to step after ``done`` (PettingZoo) keep running; a
    terminated lane contributes nothing afterwards. The loop stops early once every
    lane has ended (replications still before ``T1`` are then ``valid = False``).
    """

    def __init__(
        self,
        env: EnvBase,
        policy: torch.nn.Module,
        *,
        gamma: float,
        estimator: Estimator = "advantage",
        generator: torch.Generator | None = None,
        group: str = "agents",
        action_key: NestedKey | None = None,
        reward_key: NestedKey | None = None,
        state_keys: tuple[NestedKey, ...] | None = None,
        max_steps: int = 1_000_000,
        postproc: Callable[[TensorDictBase], TensorDictBase] | None = None,
        truncation: Truncation = "auto",
        t1_draws: int = 1,
    ):
        self.gamma = check_gamma(gamma)
        self.estimator = estimator
        self.draws = _check_draws(t1_draws)
        self.windows = lanes_for(estimator)  # per draw: Q (+ V) (+ next V)
        bs = env.batch_size
        self._check_batch(bs, estimator)
        self.lanes = self._lane_count(bs, estimator)
        self.env = env
        self.policy = policy
        self.generator = generator
        self.group = group
        self.action_key = action_key or getattr(policy, "action_key", (group, "action"))
        self.reward_key = reward_key or (group, "reward")
        self.max_steps = int(max_steps)
        self.postproc = postproc
        self.replication_shape = bs[:-1]
        keys, problem = resolve_state_keys(env, state_keys)
        if self.windows > 1 and problem is not None:
            raise ValueError(
                f"estimator={estimator!r} needs value rollouts from a saved state, but {problem}. "
                "Use estimator='q', or a learned baseline (see netpg_torchrl.objectives)."
            )
        self.state_keys = keys if problem is None else ()
        self.truncation_plan = plan_truncation(env, truncation, restorable=problem is None)
        self.truncation = self.truncation_plan.mode
        self.time_limit = describe_time_limit(env)
        self._warned = False
        self._step_kwargs = dict(
            reward_keys=env.reward_keys, action_keys=env.action_keys, done_keys=env.done_keys
        )
        # env lane read by window (draw j, window l): Q from the main lane, V and next V
        # from the draw's own value lanes
        d, w = self.draws, self.windows
        self._lane_of = torch.tensor(
            [[0, 1 + j, 1 + d + j][:w] for j in range(d)], device=env.device
        )  # [D, W]
        self._end_keys = {
            n: _flag_keys(env.done_keys, n) for n in ("done", "terminated", "truncated")
        }

    def _check_batch(self, bs: torch.Size, estimator: str) -> None:
        """Raise unless the env's batch ``bs`` ends with the lanes this collector steps."""
        lanes = lanes_for(estimator, self.draws)
        if len(bs) < 1 or bs[-1] != lanes:
            raise ValueError(
                f"env.batch_size={tuple(bs)} must end with the {lanes} rollout lane(s) the "
                f"{estimator!r} estimator needs with t1_draws={self.draws}: build the env with "
                f"batch_size=[*replications, {lanes}]."
            )

    def _lane_count(self, bs: torch.Size, estimator: str) -> int:
        """The lanes per replication, ``bs[-1]``: here fixed by the estimator and the draws."""
        return lanes_for(estimator, self.draws)

    def __iter__(self):
        while True:
            yield self.collect()

    @torch.no_grad()
    def collect(self) -> TensorDictBase:
        rep, d, w = self.replication_shape, self.draws, self.windows
        g, sg = self.generator, self.gamma**0.5
        dev = self.env.device
        # (*R, D) then (*R, D, W): for D = 1 the same draws, in the same order, as (*R)
        # then (*R, W)
        t1 = sample_geometric(self.gamma, (*rep, d), generator=g, device=dev)
        t2 = sample_geometric(sg, (*rep, d, w), generator=g, device=dev)
        offset = torch.tensor([0, 0, 1][:w], device=dev)
        start = t1.unsqueeze(-1) + offset  # [*R, D, W]
        end = start + t2
        last = int(end.max())
        if last > self.max_steps:
            raise RuntimeError(f"a horizon of {last} steps exceeds max_steps={self.max_steps}.")
        # StepCounter limits above the rollout's length: no such truncation can happen
        with raised_time_limits(self.truncation_plan.counters, last + 2):
            out = self._rollout(t1, t2, start, end, last)
        if d == 1:  # the paper's estimator: no draw dim
            out = out.squeeze(len(rep))
        self._maybe_warn(out)
        return out if self.postproc is None else self.postproc(out)

    def _rollout(self, t1, t2, start, end, last) -> TensorDictBase:
        env, rep, lanes, plan = self.env, self.replication_shape, self.lanes, self.truncation_plan
        d, w, nr = self.draws, self.windows, len(self.replication_shape)
        dev = env.device
        lane_of = self._lane_of.flatten()
        # The steps at which some replication reaches a T1, read once (one host sync
        # for the whole rollout instead of one per step).
        t1_times = set(t1.unique().tolist())
        # Steps a window's lane must survive for the sample to be complete: its window,
        # and for the main lane also s_{T1+1}, where the TD lane starts.
        need = end.clone()
        if w > 2:
            need[..., 0] = torch.maximum(end[..., 0], t1 + 1)
        is_main = torch.arange(w, device=dev) == 0
        td = env.reset()
        saved: TensorDictBase | None = None
        acc = None
        reward_t1 = None
        alive = torch.ones(*rep, lanes, dtype=torch.bool, device=dev)
        valid = torch.ones(*rep, d, dtype=torch.bool, device=dev)
        cut = torch.zeros(*rep, d, dtype=torch.bool, device=dev)
        log_sg = torch.log(torch.tensor(self.gamma**0.5, dtype=torch.float64))
        steps = 0
        for t in range(last + 1):
            if w > 1 and (t in t1_times or (w > 2 and t - 1 in t1_times)):
                td, restarted = self._restart_value_lanes(td, t, t1)
                # a restarted lane is as alive as the main lane it copies: a value lane
                # that ended during its own burn-in counts again from s_T1 / s_T1+1
                alive = torch.where(restarted, alive[..., :1], alive)
            td = self._act(td)
            hit = t in t1_times
            if hit:
                at_t1 = t1 == t  # [*R, D]
                main = self._main_lane(td)
                saved = main.clone() if saved is None else _where(at_t1, main, saved)
                valid = valid & ~(at_t1 & ~alive[..., :1])
            td = env.step(td)
            steps = t + 1
            r = self._agent_reward(td)  # [*R, L, N, 1]
            k = t - start  # [*R, D, W]
            if d == 1:  # the windows are the lanes: no gather
                rw = r.view(*rep, 1, w, *r.shape[nr + 1 :])
                alive_w = alive.view(*rep, 1, w)
            else:
                rw = r.index_select(nr, lane_of).view(*rep, d, w, *r.shape[nr + 1 :])
                alive_w = alive.index_select(nr, lane_of).view(*rep, d, w)
            active = (k >= 0) & (k <= t2) & alive_w
            wt = torch.exp(k.clamp_min(0).to(torch.float64) * log_sg).to(r.dtype)
            contrib = rw * (wt * active).view(*wt.shape, *([1] * (rw.ndim - wt.ndim)))
            acc = contrib if acc is None else acc + contrib
            if hit:
                r0 = r.select(nr, 0).unsqueeze(nr).expand(*rep, d, *r.shape[nr + 1 :])
                reward_t1 = r0.clone() if reward_t1 is None else _where_t(at_t1, r0, reward_t1)
            term, trunc = self._lane_end(td)
            ended = term | trunc
            if not bool(ended.any()):
                td = step_mdp(td, **self._step_kwargs)
                continue
            continued = trunc if plan.continue_lanes else torch.zeros_like(trunc)
            # a truncation that is not continued loses the steps after t: the sample is
            # cut if one of its windows still needed them (value lanes before their start
            # are restarted from the main lane, so only the main lane counts before then)
            stops = trunc & ~continued & alive
            stops = (stops if d == 1 else stops.index_select(nr, lane_of)).view(*rep, d, w)
            lost = stops & (t < need) & ((k >= 0) | is_main)
            cut = cut | lost.any(-1)
            alive = alive & ~(term | (trunc & ~continued))
            if not bool(alive.any()):
                # Every lane has ended: nothing is left to accumulate, and the
                # replications still before T1 have no state there (valid = False).
                late = t1 > t
                if bool(late.any()):
                    main = self._main_lane(td)
                    saved = main.clone() if saved is None else _where(late, main, saved)
                    r0 = torch.zeros(*rep, d, *r.shape[nr + 1 :], dtype=r.dtype, device=r.device)
                    reward_t1 = r0 if reward_t1 is None else _where_t(late, r0, reward_t1)
                    valid = valid & ~late
                break
            td = step_mdp(td, **self._step_kwargs)
            if plan.continue_lanes and bool(trunc.any()):
                # the process goes on from the same state; only the episode counter restarts
                td = self._reset_lanes(td, trunc, td.select(*self.state_keys))
            td = env.maybe_reset(td)
        assert saved is not None and acc is not None and reward_t1 is not None
        out = saved
        agents = {
            "q_value": acc.select(nr + 1, 0),
            "reward_T1": reward_t1,
        }
        if w > 1:
            agents["value"] = acc.select(nr + 1, 1)
        if w > 2:
            agents["next_value"] = acc.select(nr + 1, 2)
        for name, value in agents.items():
            out.set((self.group, name), value)
        out.set("T1", t1)
        out.set("T2", t2)
        if not plan.naive:
            valid = valid & ~cut  # "drop": a cut window is never used as if complete
        out.set("valid", valid)
        out.set("cut", cut)
        # every lane of every replication steps until the slowest replication is done;
        # a run's steps are counted once, at its first draw
        env_steps = torch.zeros(*rep, d, dtype=torch.int64, device=dev)
        env_steps[..., 0] = steps * lanes
        out.set("env_steps", env_steps)
        return out

    def _act(self, td: TensorDictBase) -> TensorDictBase:
        """The policy's action for every lane; a :class:`~netpg_torchrl.modules.CoupledPolicy`
        writes only the action (its ``sample``: the same draws, no log-probabilities, which
        the loss recomputes from the saved ``s_T1``, ``a_T1``)."""
        return getattr(self.policy, "sample", self.policy)(td)

    def _main_lane(self, td: TensorDictBase) -> TensorDictBase:
        """The score inputs of the main lane, ``[*R]``, seen by every draw: ``[*R, D]``."""
        main = td.select(*self.policy.in_keys, self.action_key, strict=False)[..., 0]
        nr = len(self.replication_shape)
        return main.unsqueeze(nr).expand(*self.replication_shape, self.draws)

    def _maybe_warn(self, out: TensorDictBase) -> None:
        """Warn once per collector when more than 5% of a batch is invalid or cut."""
        if self._warned:
            return
        cut, valid = out.get("cut"), out.get("valid")
        lost = (cut | ~valid).to(torch.float64).mean().item()
        if lost <= WARN_FRACTION:
            return
        self._warned = True
        by_cut = cut.to(torch.float64).mean().item()
        limit = self.time_limit or "none found (no StepCounter or max_steps attribute)"
        horizon = 1.0 / (1.0 - self.gamma)
        if by_cut == 0.0:
            fix = (
                "No sample was cut by truncation: a lower gamma (shorter T1) or fewer "
                "terminations keep more samples"
            )
        elif self.truncation_plan.naive:
            fix = (
                "truncation='terminate' uses the cut returns as if complete (biased): use "
                "truncation='auto'"
            )
        else:
            fix = (
                f"truncation={self.truncation!r} dropped the cut samples (biased towards early "
                "states and short windows): wrap the env in TorchRL's StepCounter(max_steps=...) "
                "so that truncation='extend' can lift the limit during collection, give the env "
                "reset-to-state for truncation='continue', or raise its time limit well above "
                f"1/(1-gamma) = {horizon:.0f} steps"
            )
        warnings.warn(
            f"{100 * lost:.1f}% of the two-horizon samples of a batch were invalid or cut short "
            f"({100 * by_cut:.1f}% cut by truncation; the rest ended by termination before T1, "
            f"which adds no bias but wastes samples). Env time limit: {limit}. {fix}.",
            stacklevel=3,
        )

    def _lane_end(self, td: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """``(terminated, truncated)`` of every lane, ``[*R, L]`` each, disjoint.

        An env with ``done`` but no ``terminated`` key terminates where ``done`` and
        not ``truncated``; a lane both terminated and truncated counts as terminated.
        """
        trunc = _any_flag(td, self._end_keys["truncated"])
        if self._end_keys["terminated"]:
            term = _any_flag(td, self._end_keys["terminated"])
        else:
            done = _any_flag(td, self._end_keys["done"])
            term = done if trunc is None else done & ~trunc
        if term is None:
            term = torch.zeros(td.batch_size, dtype=torch.bool, device=td.device)
        if trunc is None:
            return term, torch.zeros_like(term)
        return term, trunc & ~term

    def _agent_reward(self, td: TensorDictBase) -> torch.Tensor:
        """``("next", reward_key)`` as ``[*R, L, N, 1]``; a shared ``[*R, L, 1]`` reward is broadcast."""
        r = td.get(("next", *_as_tuple(self.reward_key)))
        nb = td.batch_dims
        if r.ndim == nb + 1:
            n = td.get(self.action_key).shape[nb]
            r = r.unsqueeze(-2).expand(*r.shape[:-1], n, r.shape[-1])
        return r

    def _restart_value_lanes(
        self, td: TensorDictBase, t: int, t1: torch.Tensor
    ) -> tuple[TensorDictBase, torch.Tensor]:
        """Reset draw ``j``'s V lane to ``s_T1`` at ``t = T1^(j)`` and its TD lane to ``s_{T1+1}``.

        ``t1`` is ``[*R, D]``. Returns the new td and the ``[*R, L]`` mask of the lanes
        restarted."""
        masks = [torch.zeros_like(t1[..., :1], dtype=torch.bool), t1 == t]
        if self.windows > 2:
            masks.append(t1 + 1 == t)
        mask = torch.cat(masks, -1)  # [*R, L]
        state = td.select(*self.state_keys)
        main = state[..., 0].unsqueeze(-1).expand(state.batch_size)
        return self._reset_lanes(td, mask, main), mask

    def _reset_lanes(
        self,
        td: TensorDictBase,
        mask: torch.Tensor,
        state: TensorDictBase,
        *,
        merged: bool = False,
        inplace: bool = False,
    ) -> TensorDictBase:
        """``env.reset(set_state=True)`` of the ``[*R, L]`` lanes in ``mask`` to ``state``.

        ``state``: a TensorDict, or a dict ``{state key: tensor}``. ``merged``: ``state``
        already holds ``td``'s own state outside ``mask`` (no merge).
        ``inplace``: the caller drops ``td``, so the state and ``"_reset"`` are set under
        its own keys, without a shallow copy first (no tensor is written in place either
        way: TorchRL sets the merged entries as new tensors).
        """
        # The whole td goes in: torchrl merges a partial reset into it, so lanes
        # that are not reset keep their observations (not zeros).
        if not merged:
            state = _where(mask, state, td.select(*self.state_keys))
        reset_td = td if inplace else td.clone(False)
        for key, value in state.items(True, True) if is_tensor_collection(state) else state.items():
            reset_td.set(key, value)
        reset_td.set("_reset", mask.unsqueeze(-1))
        return self.env.reset(reset_td, set_state=True)

    def shutdown(self) -> None:
        self.env.close()


def _as_tuple(key: NestedKey) -> tuple:
    return (key,) if isinstance(key, str) else tuple(key)


def _where(mask: torch.Tensor, a: TensorDictBase, b: TensorDictBase) -> TensorDictBase:
    return a.apply(lambda x, y: _where_t(mask, x, y), b)


def _where_t(mask: torch.Tensor, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    return torch.where(mask.view(*mask.shape, *([1] * (x.ndim - mask.ndim))), x, y)


def _flag_keys(done_keys: list[NestedKey], name: str) -> tuple[tuple, ...]:
    """The ``("next", ...)`` keys of the ``name`` flags; the root one(s) if the env has any."""
    keys = [_as_tuple(k) for k in done_keys if _as_tuple(k)[-1] == name]
    root = [k for k in keys if len(k) == 1]
    return tuple(("next", *k) for k in (root or keys))


def _any_flag(td: TensorDictBase, keys: tuple[tuple, ...]) -> torch.Tensor | None:
    """OR of the flags at ``keys``, reduced to the lanes ``[*R, L]``; ``None`` without keys."""
    out = None
    for key in keys:
        flag = td.get(key, None)
        if flag is None:
            continue
        bs = td.batch_size
        # one bool flag per lane (the usual [*B, 1]) is read as a view; more are OR-ed
        if flag.dtype == torch.bool and flag.numel() == bs.numel():
            flag = flag.view(bs)
        else:
            flag = flag.reshape(*bs, -1).any(-1)
        out = flag if out is None else out | flag
    return out
