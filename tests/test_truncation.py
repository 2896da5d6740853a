"""The estimator on a time-limited env against the exact infinite-horizon gradient.

The finite game of :mod:`tests.test_unbiasedness` (same tables, same theta, same
Bonferroni z-check) with a time limit of ``MAX_STEPS`` steps, short enough that it
cuts a large share of the two-horizon samples at ``gamma = 0.6``. Two limits:

* TorchRL's ``StepCounter(max_steps=...)`` around the game (``truncation="auto"``
  resolves to ``"extend"``: the limit is lifted for the rollout);
* a game with its own limit and reset-to-state (``"auto"`` resolves to
  ``"continue"``: a truncated lane is reset to its own state).

Both must be unbiased for the gradient of the *infinite-horizon* value (Lemma
``lem_unb``); the naive ``"terminate"`` (a cut return used as if complete) and
``"drop"`` (cut samples discarded: a selection of early states and short windows)
are negative controls the same check rejects.
"""

from __future__ import annotations

import functools
import warnings

import pytest
import torch
from tensordict import TensorDict
from test_unbiasedness import GAMMA, Z_CRIT, K, N, S, _exact_gradient, _max_z, _template, _theta
from torchrl.data import Categorical, Composite
from torchrl.envs import StepCounter, TransformedEnv

from netpg_torchrl.collectors import TwoHorizonCollector, lanes_for
from netpg_torchrl.envs.finite_game import FiniteMarkovPotentialGame
from netpg_torchrl.modules import (
    CoupledCategoricalHead,
    CoupledPolicy,
    MLPFeatures,
    make_belief_copies,
)
from netpg_torchrl.objectives import NetPGLoss

MAX_STEPS = 3  # P(T1 >= 3) = 0.6^3 ~ 0.22, and more windows cross it
R = 10_000


class TimeLimitedGame(FiniteMarkovPotentialGame):
    """The finite game with its own time limit (``truncated`` once ``max_steps`` steps ran).

    The step counter lives in the env; ``reset`` (also to a state) restarts it for
    the lanes reset, as a time limit does. The dynamics do not depend on it.
    """

    def __init__(self, *, max_steps: int, **kwargs):
        self.max_steps = int(max_steps)
        super().__init__(**kwargs)

    def _make_spec(self):
        super()._make_spec()
        b = self.batch_size
        flag = Categorical(2, shape=(*b, 1), dtype=torch.bool)
        self.done_spec = Composite(
            done=flag, terminated=flag.clone(), truncated=flag.clone(), shape=b
        )
        self._count = torch.zeros(b, dtype=torch.int64)

    def _reset(self, tensordict=None, set_state: bool = False, **kwargs):
        out = super()._reset(tensordict, set_state=set_state, **kwargs)
        mask = torch.ones(self.batch_size, dtype=torch.bool)
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict.get("_reset").reshape(self.batch_size)
        self._count = torch.where(mask, 0, self._count)
        return out

    def _step(self, tensordict):
        out = super()._step(tensordict)
        self._count = self._count + 1
        trunc = (self._count >= self.max_steps).unsqueeze(-1)
        out.set("truncated", trunc)
        out.set("done", trunc | out.get("terminated"))
        return out


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _env(limit: str, estimator: str):
    bs = [R, lanes_for(estimator)]
    if limit == "step_counter":
        return TransformedEnv(
            FiniteMarkovPotentialGame(n_agents=N, n_states=S, n_actions=K, batch_size=bs, seed=3),
            StepCounter(max_steps=MAX_STEPS),
        )
    return TimeLimitedGame(
        max_steps=MAX_STEPS, n_agents=N, n_states=S, n_actions=K, batch_size=bs, seed=3
    )


@functools.cache
def _estimates(limit: str, estimator: str, truncation: str, coupled: bool = True):
    """Per-replication gradient estimates ``[R, N, K, S]`` and the batch."""
    theta = TensorDict({"weight": _theta()}, [N])
    copies = make_belief_copies(theta.unsqueeze(0).expand(R, N).clone(), init="exact")
    head = CoupledCategoricalHead(copies, features=MLPFeatures(_template()), coupled=coupled)
    policy = CoupledPolicy(head, generator=_gen(2))
    col = TwoHorizonCollector(
        _env(limit, estimator),
        policy,
        gamma=GAMMA,
        estimator=estimator,
        generator=_gen(4),
        truncation=truncation,
    )
    with warnings.catch_warnings():  # the cut-fraction warning is tested in test_collector
        warnings.simplefilter("ignore", UserWarning)
        batch = col.collect()
    loss = NetPGLoss(policy, estimator=estimator, gamma=GAMMA)
    loss(batch)["loss_netpg"].backward()
    grad = -policy.copies["weight"].grad  # [R, N_h, N_o, K, S]
    return torch.diagonal(grad, dim1=1, dim2=2).movedim(-1, 1), batch, col


HANDLED = [
    ("step_counter", "q", "extend"),
    ("own_limit", "q", "continue"),
    ("own_limit", "advantage", "continue"),
    ("own_limit", "td", "continue"),
]


@pytest.mark.parametrize("limit, estimator, resolved", HANDLED)
def test_default_handling_is_unbiased_for_the_infinite_horizon_gradient(limit, estimator, resolved):
    est, batch, col = _estimates(limit, estimator, "auto")
    assert col.truncation == "auto"
    assert bool(col.truncation_plan.counters) == (resolved == "extend")
    assert col.truncation_plan.continue_lanes == (resolved == "continue")
    assert (batch["T1"] >= MAX_STEPS).float().mean() > 0.15, "the limit must bite"
    assert batch["valid"].all() and not batch["cut"].any()
    exact = _exact_gradient(True)
    assert exact.abs().max() > 10 * (est.std(0) / R**0.5).max(), "the check would be vacuous"
    assert _max_z(est, exact) <= Z_CRIT


@pytest.mark.parametrize("limit", ["step_counter", "own_limit"])
@pytest.mark.parametrize("truncation", ["terminate", "drop"])
def test_naive_and_dropping_treatments_are_rejected(limit, truncation):
    est, batch, _ = _estimates(limit, "q", truncation)
    cut = batch["cut"].float().mean()
    assert cut > 0.3, "truncation must cut a good share of the samples"
    if truncation == "drop":
        assert torch.equal(batch["valid"], ~batch["cut"])
    else:  # the naive treatment uses the cut returns as if complete
        assert (batch["valid"] & batch["cut"]).any()
    assert _max_z(est, _exact_gradient(True)) > Z_CRIT


def test_step_counter_limit_is_restored_after_collect():
    _, _, col = _estimates("step_counter", "q", "auto")
    (counter,) = col.truncation_plan.counters
    assert counter.max_steps == MAX_STEPS
    assert col.time_limit == "StepCounter(max_steps=3)"


def test_transformed_finite_game_refuses_value_rollouts_it_cannot_restore():
    # TransformedEnv passes the base env only its state_spec keys on reset: the
    # finite game's "state" (an observation) would be dropped, every value lane
    # restarted at s_0 instead of s_T1. The collector says so instead.
    env = TransformedEnv(
        FiniteMarkovPotentialGame(n_agents=N, n_states=S, n_actions=K, batch_size=[4, 2]),
        StepCounter(max_steps=MAX_STEPS),
    )
    theta = TensorDict({"weight": _theta()}, [N])
    copies = make_belief_copies(theta.unsqueeze(0).expand(4, N).clone(), init="exact")
    policy = CoupledPolicy(CoupledCategoricalHead(copies, features=MLPFeatures(_template())))
    with pytest.raises(ValueError, match=r"does not forward the state keys \['state'\]"):
        TwoHorizonCollector(env, policy, gamma=GAMMA, estimator="advantage")
    with pytest.raises(ValueError, match="truncation='continue' resets a truncated lane"):
        TwoHorizonCollector(
            TransformedEnv(
                FiniteMarkovPotentialGame(n_agents=N, n_states=S, n_actions=K, batch_size=[4, 1]),
                StepCounter(max_steps=MAX_STEPS),
            ),
            policy,
            gamma=GAMMA,
            estimator="q",
            truncation="continue",
        )
