"""Monte-Carlo check that the NetPG gradient estimate is unbiased (Lemma ``lem_unb``).

On a 2-state, 3-agent, 2-action identical-interest game the exact gradient
``nabla_i u(theta)`` comes from autograd through the Bellman solve
(:func:`~netpg_torchrl.envs.finite_game.exact_value`). ``R`` replications of the
two-horizon collector + :class:`NetPGLoss` give ``R`` independent estimates of it
(one backward pass: the loss sums over replications, each replication's copies only
enter its own term). Per coordinate the mean must lie within ``z * se`` of the
exact value, ``se`` the sample standard error and ``z`` the two-sided normal
quantile for a family-wise false-alarm rate ``ALPHA`` over all coordinates
(Bonferroni). The negative controls show the same check has the power to reject
a wrong scale, a wrong discount and a wrong policy class.
"""

from __future__ import annotations

import functools
from statistics import NormalDist

import pytest
import torch
from tensordict import TensorDict

from netpg_torchrl.collectors import TwoHorizonCollector, lanes_for
from netpg_torchrl.envs.finite_game import FiniteMarkovPotentialGame, exact_value, joint_actions
from netpg_torchrl.modules import (
    CoupledCategoricalHead,
    CoupledPolicy,
    MLPFeatures,
    make_belief_copies,
    mellowmax_others,
    stack_module_params,
)
from netpg_torchrl.objectives import NetPGLoss

N, S, K = 3, 2, 2
# gamma = 0.6 keeps the horizons short (E[T1] = 1.5, E[T2] ~ 3.4) so that
# R = 10_000 replications collect in about a second per estimator; the exact
# gradient is then ~20 standard errors away from (1 - gamma) times itself.
GAMMA = 0.6
R = 10_000
ALPHA = 1e-3
N_COORDS = N * K * S  # one linear layer [K, S] per agent
Z_CRIT = NormalDist().inv_cdf(1 - ALPHA / (2 * N_COORDS))  # ~3.94
CASES = [(e, c) for e in ("q", "advantage", "td") for c in (True, False)]


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _template() -> torch.nn.Module:
    return torch.nn.Linear(S, K, bias=False)


@functools.lru_cache(maxsize=1)
def _theta() -> torch.Tensor:
    """The true parameters ``[N, K, S]`` (weights of one linear layer per agent)."""
    torch.manual_seed(0)  # only the modules' init, immediately overwritten
    theta = stack_module_params([_template() for _ in range(N)])
    g = _gen(1)
    return theta.apply(lambda p: torch.randn(p.shape, generator=g))["weight"]


def _game(batch_size=()) -> FiniteMarkovPotentialGame:
    return FiniteMarkovPotentialGame(
        n_agents=N, n_states=S, n_actions=K, batch_size=batch_size, seed=3
    )


@functools.cache
def _collect(estimator: str, coupled: bool):
    """One two-horizon sample per replication; every replication has the same theta."""
    theta = TensorDict({"weight": _theta()}, [N])
    copies = make_belief_copies(theta.unsqueeze(0).expand(R, N).clone(), init="exact")
    head = CoupledCategoricalHead(copies, features=MLPFeatures(_template()), coupled=coupled)
    policy = CoupledPolicy(head, generator=_gen(2))
    env = _game([R, lanes_for(estimator)])
    col = TwoHorizonCollector(env, policy, gamma=GAMMA, estimator=estimator, generator=_gen(4))
    return policy, col.collect()


def _estimates(estimator: str, coupled: bool, *, unbiased_scale: bool = True) -> torch.Tensor:
    """Per-replication ``hat(nabla)_i u_i``: ``[R, N, K, S]`` (minus the loss gradient)."""
    policy, batch = _collect(estimator, coupled)
    policy.zero_grad(set_to_none=True)
    loss = NetPGLoss(policy, estimator=estimator, gamma=GAMMA, unbiased_scale=unbiased_scale)
    loss(batch)["loss_netpg"].backward()
    grad = -policy.copies["weight"].grad  # [R, N_h, N_o, K, S]
    return torch.diagonal(grad, dim1=1, dim2=2).movedim(-1, 1)


def _exact_gradient(coupled: bool, gamma: float = GAMMA) -> torch.Tensor:
    """``nabla_theta u`` ``[N, K, S]`` by autograd through the Bellman solve."""
    w = _theta().clone().requires_grad_()
    # Call the feature map directly: the head would wrap the copies as Parameters.
    copies = TensorDict({"weight": w.unsqueeze(0).expand(N, N, K, S).unsqueeze(0)}, [1, N, N])
    obs = torch.eye(S).unsqueeze(1).expand(S, N, S).unsqueeze(0)  # [1, S lanes, N, S]
    x = MLPFeatures(_template())(copies, obs, 1)  # [1, S, N_h, N_o, K]
    z = x - mellowmax_others(x, dim=-2) if coupled else x
    z = torch.diagonal(z, dim1=-3, dim2=-2).movedim(-1, -2)[0]  # [S, N, K]
    (grad,) = torch.autograd.grad(exact_value(_game(), torch.softmax(z, -1), gamma), w)
    return grad


def _max_z(samples: torch.Tensor, exact: torch.Tensor) -> float:
    mean = samples.mean(0)
    se = samples.std(0) / samples.shape[0] ** 0.5
    return ((mean - exact) / se).abs().max().item()


@pytest.mark.parametrize("estimator, coupled", CASES)
def test_gradient_estimate_is_unbiased(estimator, coupled):
    est = _estimates(estimator, coupled)
    exact = _exact_gradient(coupled)
    se = est.std(0) / R**0.5
    assert exact.abs().max() > 10 * se.max(), "the check would be vacuous"
    assert _max_z(est, exact) <= Z_CRIT


@pytest.mark.parametrize("estimator, coupled", CASES)
def test_literal_eq_def_sg_is_biased_by_one_minus_gamma(estimator, coupled):
    # Without 1/(1-gamma) the mean is (1-gamma) nabla u: the check must reject it ...
    est = _estimates(estimator, coupled, unbiased_scale=False)
    exact = _exact_gradient(coupled)
    assert _max_z(est, exact) > Z_CRIT
    # ... and accept the scaled target, so the rejection is the scale and nothing else.
    assert _max_z(est, (1 - GAMMA) * exact) <= Z_CRIT


@pytest.mark.parametrize("estimator", ["q", "td"])
def test_check_rejects_a_wrong_discount(estimator):
    # The exact gradient at a neighbouring discount (0.7 instead of 0.6).
    est = _estimates(estimator, True)
    assert _max_z(est, _exact_gradient(True, gamma=0.7)) > Z_CRIT


@pytest.mark.parametrize("coupled", [True, False])
def test_check_rejects_the_other_policy_class(coupled):
    # The gradient of the coupled (mellowmax) policy is not the independent one's.
    est = _estimates("advantage", coupled)
    assert _max_z(est, _exact_gradient(not coupled)) > Z_CRIT


def _exact_q_v() -> tuple[torch.Tensor, torch.Tensor]:
    """``Q(s, a)`` ``[S, K^N]`` and ``V(s)`` ``[S]`` of the coupled policy, written out."""
    game = _game()
    with torch.no_grad():
        w = _theta()
        copies = TensorDict({"weight": w.unsqueeze(0).expand(N, N, K, S).unsqueeze(0)}, [1, N, N])
        obs = torch.eye(S).unsqueeze(1).expand(S, N, S).unsqueeze(0)
        x = MLPFeatures(_template())(copies, obs, 1)
        z = torch.diagonal(x - mellowmax_others(x, dim=-2), dim1=-3, dim2=-2).movedim(-1, -2)[0]
        pi = torch.softmax(z, -1).double()  # [S, N, K]
    ja = joint_actions(N, K)
    joint = torch.ones(S, len(ja), dtype=torch.float64)
    for s in range(S):
        for a, acts in enumerate(ja.tolist()):
            for n, k in enumerate(acts):
                joint[s, a] *= pi[s, n, k]
    r, p = game.reward_table.double(), game.transition.double()
    r_pi = (joint * r).sum(-1)
    p_pi = torch.einsum("sa,sat->st", joint, p)
    v = torch.linalg.solve(torch.eye(S, dtype=torch.float64) - GAMMA * p_pi, r_pi)
    q = r + GAMMA * torch.einsum("sat,t->sa", p, v)
    # (exact_value needs float32 probs: its einsum mixes them with the float32 tables)
    assert torch.allclose(v[0].float(), exact_value(game, pi.float(), GAMMA), atol=1e-5)
    return q, v


def test_q_and_value_estimates_are_unbiased_given_s_and_a():
    # Lemma lem_q_unb, conditionally on (s_T1, a_T1): E[hat Q] = Q, E[hat V] = V(s_T1),
    # E[r + gamma hat V(s_T1+1)] = Q (the TD target), checked cell by cell.
    _, batch = _collect("td", True)
    q, v = _exact_q_v()
    state = batch["agents", "observation"][:, 0].argmax(-1)
    joint = _game().joint_index(batch["agents", "action"])
    a = batch["agents"]
    targets = {
        "q_value": (a["q_value"][:, 0, 0], lambda s, j: q[s, j]),
        "value": (a["value"][:, 0, 0], lambda s, j: v[s]),
        "td_target": (
            a["reward_T1"][:, 0, 0] + GAMMA * a["next_value"][:, 0, 0],
            lambda s, j: q[s, j],
        ),
    }
    cells = [
        (s, j) for s in range(S) for j in range(K**N) if ((state == s) & (joint == j)).sum() >= 50
    ]
    assert len(cells) >= 8
    z = NormalDist().inv_cdf(1 - ALPHA / (2 * len(cells) * len(targets)))
    for name, (sample, exact) in targets.items():
        for s, j in cells:
            x = sample[(state == s) & (joint == j)].double()
            se = x.std() / len(x) ** 0.5
            assert abs(x.mean() - exact(s, j)) <= z * se, (name, s, j)
