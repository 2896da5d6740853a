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
``"valid"``                        ``[*R]``       False if the episode terminated before ``T1``
``"env_steps"``                    ``[*R]``       env steps spent per replication (all lanes)
=================================  =============  ==============================================

A lane that terminates stops accumulating (terminal states are absorbing with zero
reward); a replication whose main lane terminates before ``T1`` has no sample at
``T1`` and contributes a zero gradient (``valid = False``): the absorbing terminal
state has zero reward and value, so this adds no bias for episodic games.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Literal

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.envs import EnvBase
from torchrl.envs.utils import step_mdp

from netpg_torchrl.collectors.horizons import check_gamma, sample_geometric
from netpg_torchrl.functional.returns import ESTIMATORS

__all__ = ["TwoHorizonCollector", "Estimator", "lanes_for", "ESTIMATORS"]

Estimator = Literal["q", "advantage", "td"]
_LANES = {"q": 1, "advantage": 2, "td": 3}


def lanes_for(estimator: str) -> int:
    """How many rollout lanes per replication ``estimator`` needs (env batch ``[*R, L]``)."""
    if estimator not in _LANES:
        raise ValueError(f"estimator={estimator!r} is not one of {ESTIMATORS}.")
    return _LANES[estimator]


class TwoHorizonCollector:
    """Collects one two-horizon sample per replication (Algorithm ``alg_est_PG``).

    Args:
        env: a TorchRL env with batch size ``[*R, lanes_for(estimator)]``. For the
            advantage and TD estimators it must support reset-to-state
            (``_supports_set_state = True``) and name the keys of its Markov state
            in ``state_keys`` (or pass ``state_keys=``).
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

    Sub-envs that terminate are reset (``env.maybe_reset``, never to a saved state)
    so that envs which refuse to step after ``done`` (PettingZoo) keep running; a
    terminated lane contributes nothing afterwards. The loop stops early once every
    lane has terminated (replications still before ``T1`` are then ``valid = False``).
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
    ):
        self.gamma = check_gamma(gamma)
        self.estimator = estimator
        self.lanes = lanes_for(estimator)
        bs = env.batch_size
        if len(bs) < 1 or bs[-1] != self.lanes:
            raise ValueError(
                f"env.batch_size={tuple(bs)} must end with the {self.lanes} rollout lane(s) the "
                f"{estimator!r} estimator needs: build the env with batch_size=[*replications, {self.lanes}]."
            )
        self.env = env
        self.policy = policy
        self.generator = generator
        self.group = group
        self.action_key = action_key or getattr(policy, "action_key", (group, "action"))
        self.reward_key = reward_key or (group, "reward")
        self.max_steps = int(max_steps)
        self.postproc = postproc
        self.replication_shape = bs[:-1]
        if self.lanes > 1:
            if not getattr(env, "_supports_set_state", False):
                raise ValueError(
                    f"estimator={estimator!r} needs value rollouts from a saved state, but "
                    f"{type(env).__name__} cannot be reset to a state (_supports_set_state is False). "
                    "Use estimator='q', or a learned baseline (see netpg_torchrl.objectives)."
                )
            keys = state_keys or getattr(env, "state_keys", None)
            if not keys:
                raise ValueError(
                    f"{type(env).__name__} does not say which keys hold its state: pass state_keys=... "
                    "or give the env a `state_keys` attribute."
                )
            self.state_keys = tuple(keys)
        else:
            self.state_keys = ()
        self._step_kwargs = dict(
            reward_keys=env.reward_keys, action_keys=env.action_keys, done_keys=env.done_keys
        )

    def __iter__(self):
        while True:
            yield self.collect()

    @torch.no_grad()
    def collect(self) -> TensorDictBase:
        env, rep, lanes = self.env, self.replication_shape, self.lanes
        g, sg = self.generator, self.gamma**0.5
        dev = env.device
        t1 = sample_geometric(self.gamma, rep, generator=g, device=dev)
        t2 = sample_geometric(sg, (*rep, lanes), generator=g, device=dev)
        offset = torch.tensor([0, 0, 1][:lanes], device=dev)
        start = t1.unsqueeze(-1) + offset  # [*R, L]
        end = start + t2
        last = int(end.max())
        if last > self.max_steps:
            raise RuntimeError(f"a horizon of {last} steps exceeds max_steps={self.max_steps}.")

        td = env.reset()
        saved: TensorDictBase | None = None
        acc = None
        reward_t1 = None
        alive = torch.ones(*rep, lanes, dtype=torch.bool, device=dev)
        valid = torch.ones(rep, dtype=torch.bool, device=dev)
        log_sg = torch.log(torch.tensor(sg, dtype=torch.float64))
        steps = 0
        for t in range(last + 1):
            if lanes > 1:
                td, restarted = self._restart_value_lanes(td, t, t1)
                # a restarted lane is as alive as the main lane it copies: a value lane
                # that terminated during its own burn-in counts again from s_T1 / s_T1+1
                alive = torch.where(restarted, alive[..., :1], alive)
            td = self.policy(td)
            at_t1 = t1 == t
            hit = bool(at_t1.any())
            if hit:
                main = td.select(*self.policy.in_keys, self.action_key, strict=False)[
                    ..., 0
                ].clone()
                saved = main if saved is None else _where(at_t1, main, saved)
                valid = valid & ~(at_t1 & ~alive[..., 0])
            td = env.step(td)
            steps = t + 1
            r = self._agent_reward(td)
            k = t - start  # [*R, L]
            active = (k >= 0) & (k <= t2) & alive
            w = torch.exp(k.clamp_min(0).to(torch.float64) * log_sg).to(r.dtype)
            contrib = r * (w * active).view(*w.shape, *([1] * (r.ndim - w.ndim)))
            acc = contrib if acc is None else acc + contrib
            if hit:
                r0 = r.select(len(rep), 0)
                reward_t1 = r0.clone() if reward_t1 is None else _where_t(at_t1, r0, reward_t1)
            done_now = _lane_done(td, self.env)
            alive = alive & ~done_now
            if bool(done_now.any()) and not bool(alive.any()):
                # Every lane has terminated: nothing is left to accumulate, and the
                # replications still before T1 have no state there (valid = False).
                late = t1 > t
                if bool(late.any()):
                    main = td.select(*self.policy.in_keys, self.action_key, strict=False)
                    main = main[..., 0].clone()
                    saved = main if saved is None else _where(late, main, saved)
                    r0 = torch.zeros_like(r.select(len(rep), 0))
                    reward_t1 = r0 if reward_t1 is None else _where_t(late, r0, reward_t1)
                    valid = valid & ~late
                break
            td = step_mdp(td, **self._step_kwargs)
            if bool(done_now.any()):
                td = env.maybe_reset(td)
        assert saved is not None and acc is not None and reward_t1 is not None
        out = saved
        agents = {
            "q_value": acc.select(len(rep), 0),
            "reward_T1": reward_t1,
        }
        if lanes > 1:
            agents["value"] = acc.select(len(rep), 1)
        if lanes > 2:
            agents["next_value"] = acc.select(len(rep), 2)
        for name, value in agents.items():
            out.set((self.group, name), value)
        out.set("T1", t1)
        out.set("T2", t2)
        out.set("valid", valid)
        # every lane of every replication steps until the slowest replication is done
        out.set("env_steps", torch.full(rep, steps * lanes, dtype=torch.int64, device=dev))
        return out if self.postproc is None else self.postproc(out)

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
        """Reset lane 1 to ``s_T1`` at ``t = T1`` and lane 2 to ``s_{T1+1}`` at ``t = T1 + 1``.

        Returns the new td and the ``[*R, L]`` mask of the lanes restarted."""
        masks = [torch.zeros_like(t1, dtype=torch.bool), t1 == t]
        if self.lanes > 2:
            masks.append(t1 + 1 == t)
        mask = torch.stack(masks, -1)  # [*R, L]
        if not bool(mask.any()):
            return td, mask
        state = td.select(*self.state_keys)
        main = state[..., 0].unsqueeze(-1).expand(state.batch_size)
        # The whole td goes in: torchrl merges a partial reset into it, so lanes
        # that are not reset keep their observations (not zeros).
        reset_td = td.clone(False).update(_where(mask, main, state))
        reset_td.set("_reset", mask.unsqueeze(-1))
        return self.env.reset(reset_td, set_state=True), mask

    def shutdown(self) -> None:
        self.env.close()


def _as_tuple(key: NestedKey) -> tuple:
    return (key,) if isinstance(key, str) else tuple(key)


def _where(mask: torch.Tensor, a: TensorDictBase, b: TensorDictBase) -> TensorDictBase:
    return a.apply(lambda x, y: _where_t(mask, x, y), b)


def _where_t(mask: torch.Tensor, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    return torch.where(mask.view(*mask.shape, *([1] * (x.ndim - mask.ndim))), x, y)


def _lane_done(td: TensorDictBase, env: EnvBase) -> torch.Tensor:
    done = td.get(("next", "done"), None)
    if done is None:
        return torch.zeros(td.batch_size, dtype=torch.bool, device=td.device)
    return done.reshape(*td.batch_size, -1).any(-1)
