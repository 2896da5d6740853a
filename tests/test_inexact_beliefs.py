"""What the NetPG gradient estimate has as its mean when the beliefs are *inexact*.

The unbiasedness lemma (``lem_unb``: the estimate is unbiased for ``nabla_i u_i``)
assumes that every agent knows the others' parameters. With inexact beliefs (the
default ``belief_init="independent"``), the coupled policy's pipeline uses them in two
different ways:

* **behaviour**: every agent ``n`` *acts* with its own view, ``a_n ~ pi_n(. | s;
  hat(theta)^n)`` (networked policy gradient play, Algorithm ``alg_DFP``, line 3): the
  states, ``hat Q`` and ``hat V`` belong to this behaviour joint policy ``pi_b``;
* **score**: holder ``i`` differentiates ``sum_n log pi_n(a_n | s; hat(theta)^i)``,
  every agent's probability *as holder i believes it* (the networked policy gradient
  estimate, eq. ``eq_def_sg``).

So, with ``c = 1/(1 - gamma)`` (``NetPGLoss``'s default scale) and ``s_T1`` drawn from
the normalised discounted occupancy of ``pi_b`` (``T1 ~ Geom(1 - gamma)`` steps from
``s_0``), the mean of holder ``i``'s estimate is

    g_i = c E_{s ~ d_b, a ~ pi_b(.|s)} [ R_i(s, a) sum_n nabla_{theta_i} log pi_n(a_n | s; hat(theta)^i) ]
        = sum_s D_b(s) sum_a pi_b(a|s) R_i(s, a) sum_n nabla_{theta_i} log pi_n(a_n | s; hat(theta)^i)

with ``D_b = e_{s_0}^T (I - gamma P_b)^{-1}`` (the unnormalised occupancy: ``c`` cancels
the ``1 - gamma`` of the normalisation), ``R_i = Q_i^b(s, a)`` (agent ``i``'s own reward;
identical for all agents in this game) for the Q estimator and ``Q_i^b(s, a) -
V_i^b(s)`` for the advantage and TD estimators: given ``(s_T1, a_T1)``, ``hat Q`` and
``hat V`` are unbiased for the behaviour policy's ``Q^b`` and ``V^b`` (the lemma on the
two-horizon estimates, ``lem_q_unb``), and so is the TD target ``r + gamma hat V(s')``
for ``Q^b``. With exact beliefs ``pi_b`` is the true policy and ``g_i = nabla_i u_i``;
with inexact ones it is not, and the baseline ``V^b`` no longer cancels, because
``E_{a_n ~ pi_n(hat(theta)^n)} nabla log pi_n(a_n; hat(theta)^i) != 0`` for ``n != i``:
the Q and the advantage estimators then estimate *different* vectors. (Independent
policies ignore the beliefs: for them nothing changes.)

The test computes ``g_i`` exactly (enumeration of joint actions, Bellman solve of
``pi_b``, autograd for the score, everything written out here in float64 from the
game's tables, independently of the library's policy code), checks the formula
against the exact gradient when the beliefs are exact, and checks the library's
collector + :class:`NetPGLoss` + backward against it by Monte Carlo with a
Bonferroni-corrected z-bound, as ``tests/test_unbiasedness.py`` does. Negative
controls: the same Monte-Carlo means are rejected against ``nabla_i u_i`` at the true
parameters and against the gradient holder ``i`` would get if its beliefs were the
truth, and the Q and advantage means are far apart.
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
    stack_module_params,
)
from netpg_torchrl.objectives import NetPGLoss

# The game and the sampling budget of tests/test_unbiasedness.py.
N, S, K = 3, 2, 2
GAMMA = 0.6
R = 10_000
ALPHA = 1e-3
N_COORDS = N * K * S  # one linear layer [K, S] per agent
Z_CRIT = NormalDist().inv_cdf(1 - ALPHA / (2 * N_COORDS))  # ~3.94
ESTIMATORS = ("q", "advantage", "td")
# What each estimator's hat R_i has as its conditional mean given (s_T1, a_T1).
TARGET = {"q": "q", "advantage": "advantage", "td": "advantage"}


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _template() -> torch.nn.Module:
    return torch.nn.Linear(S, K, bias=False)


def _game(batch_size=()) -> FiniteMarkovPotentialGame:
    return FiniteMarkovPotentialGame(
        n_agents=N, n_states=S, n_actions=K, batch_size=batch_size, seed=3
    )


@functools.lru_cache(maxsize=1)
def _theta() -> torch.Tensor:
    """The true parameters ``[N, K, S]`` (as in tests/test_unbiasedness.py)."""
    torch.manual_seed(0)  # only the modules' init, immediately overwritten
    theta = stack_module_params([_template() for _ in range(N)])
    g = _gen(1)
    return theta.apply(lambda p: torch.randn(p.shape, generator=g))["weight"]


@functools.lru_cache(maxsize=2)
def _copies(init: str) -> torch.Tensor:
    """Fixed belief copies ``[N_h, N_o, K, S]``; the diagonal is the truth."""
    params = TensorDict({"weight": _theta()}, [N])
    return make_belief_copies(params, init=init, generator=_gen(5))["weight"]


# ---------------------------------------------------------------------------
# The exact mean, written out from the game's tables (float64)
# ---------------------------------------------------------------------------


def _holder_log_probs(w: torch.Tensor) -> torch.Tensor:
    """``log pi_n(k | s; hat(theta)^h)`` ``[N_h, N_n, K, S]`` from copies ``w [N_h, N_o, K, S]``.

    With one-hot observations the linear features are ``x^h_j(k | s) = w[h, j, k, s]``;
    eq. ``eq_policy``: ``z^h_n = x^h_n - log(1/(N-1) sum_{j != n} exp x^h_j)``.
    """
    n = w.shape[1]
    z = torch.empty_like(w)
    for j in range(n):
        others = [m for m in range(n) if m != j]
        mm = torch.logsumexp(w[:, others], dim=1) - torch.log(torch.tensor(n - 1.0))
        z[:, j] = w[:, j] - mm
    return torch.log_softmax(z, dim=2)


def _joint(logp_b: torch.Tensor) -> torch.Tensor:
    """``log pi_b(a | s)`` ``[S, A]`` of the product policy with ``logp_b [N, K, S]``."""
    ja = joint_actions(N, K)  # [A, N]
    return logp_b[torch.arange(N), ja].sum(1).T  # [A, N, S] -> [A, S] -> [S, A]


def _behaviour_tables(w: torch.Tensor):
    """``pi_b [S, A]``, ``Q^b [S, A]``, ``V^b [S]``, ``D_b [S]`` of the behaviour policy."""
    game = _game()
    logp = _holder_log_probs(w)
    own = logp[torch.arange(N), torch.arange(N)]  # agent n acts with its own view: [N, K, S]
    pi_b = _joint(own).exp()
    r, p = game.reward_table.double(), game.transition.double()
    eye = torch.eye(S, dtype=torch.float64)
    r_b = (pi_b * r).sum(-1)
    p_b = torch.einsum("sa,sat->st", pi_b, p)
    v = torch.linalg.solve(eye - GAMMA * p_b, r_b)
    q = r + GAMMA * torch.einsum("sat,t->sa", p, v)
    # D_b(s) = sum_t gamma^t P(s_t = s | s_0): row s_0 of (I - gamma P_b)^{-1}
    occ = torch.linalg.solve(eye - GAMMA * p_b.T, eye[game.initial_state])
    return pi_b, q, v, occ


def exact_mean(copies: torch.Tensor, target: str) -> torch.Tensor:
    """``g_i`` of the module docstring for every holder ``i``: ``[N, K, S]``."""
    w0 = copies.double()
    with torch.no_grad():
        pi_b, q, v, occ = _behaviour_tables(w0)
        r_hat = q if target == "q" else q - v.unsqueeze(-1)
        weight = occ.unsqueeze(-1) * pi_b * r_hat  # [S, A], held fixed
    w = w0.clone().requires_grad_()
    eye = torch.eye(N, dtype=torch.bool).view(N, N, 1, 1)
    w_eff = torch.where(eye, w, w.detach())  # holder h differentiates only its own theta_h
    logp = _holder_log_probs(w_eff)  # [N_h, N_n, K, S]
    score = torch.stack([_joint(logp[h]) for h in range(N)])  # [N_h, S, A]
    (grad,) = torch.autograd.grad((weight * score).sum(), w)
    return torch.diagonal(grad, dim1=0, dim2=1).movedim(-1, 0)  # [N, K, S]


def true_gradient(w: torch.Tensor) -> torch.Tensor:
    """``nabla_{theta_i} u`` ``[N, K, S]`` of the joint policy whose agents all use ``w [N, K, S]``.

    Autograd through :func:`exact_value` (the Bellman solve); ``w`` plays the role of
    exact copies ``w[h, j] = w[j]``.
    """
    w = w.double().clone().requires_grad_()
    copies = w.unsqueeze(0).expand(N, N, K, S)
    logp = _holder_log_probs(copies)
    probs = logp[torch.arange(N), torch.arange(N)].exp().permute(2, 0, 1)  # [S, N, K]
    game = _game()
    game.reward_table, game.transition = game.reward_table.double(), game.transition.double()
    (grad,) = torch.autograd.grad(exact_value(game, probs, GAMMA), w)
    return grad


# ---------------------------------------------------------------------------
# The library's pipeline, R independent replications with the same copies
# ---------------------------------------------------------------------------


@functools.cache
def _estimates(estimator: str) -> torch.Tensor:
    """Per-replication ``hat(nabla)_i u_i`` with the inexact copies: ``[R, N, K, S]``."""
    copies = (
        TensorDict({"weight": _copies("independent")}, [N, N]).unsqueeze(0).expand(R, N, N).clone()
    )
    head = CoupledCategoricalHead(copies, features=MLPFeatures(_template()), coupled=True)
    policy = CoupledPolicy(head, generator=_gen(2))
    env = _game([R, lanes_for(estimator)])
    batch = TwoHorizonCollector(
        env, policy, gamma=GAMMA, estimator=estimator, generator=_gen(4)
    ).collect()
    loss = NetPGLoss(policy, estimator=estimator, gamma=GAMMA)
    loss(batch)["loss_netpg"].backward()
    grad = -policy.copies["weight"].grad  # [R, N_h, N_o, K, S]
    return torch.diagonal(grad, dim1=1, dim2=2).movedim(-1, 1).double()


def _max_z(samples: torch.Tensor, exact: torch.Tensor) -> float:
    mean = samples.mean(0)
    se = samples.std(0) / samples.shape[0] ** 0.5
    return ((mean - exact) / se).abs().max().item()


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return ((a - b).norm() / max(a.norm(), b.norm())).item()


# ---------------------------------------------------------------------------
# Tests
# ---------------------------------------------------------------------------


def test_beliefs_are_inexact():
    w = _copies("independent")
    off = ~torch.eye(N, dtype=torch.bool)
    err = (w - _theta().unsqueeze(0))[off]  # every holder's belief error about every other
    assert err.abs().amax(dim=(-2, -1)).min() > 0.5, "the beliefs would be nearly exact"


@pytest.mark.parametrize("target", ["q", "advantage"])
def test_exact_mean_is_the_gradient_when_beliefs_are_exact(target):
    # The formula reduces to the unbiasedness lemma's nabla_i u_i: a check of the formula
    # itself through an independent route (autograd through the Bellman solve).
    g = exact_mean(_copies("exact"), target)
    torch.testing.assert_close(g, true_gradient(_theta()), rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("estimator", ESTIMATORS)
def test_mean_with_inexact_beliefs_is_the_behaviour_formula(estimator):
    est = _estimates(estimator)
    g = exact_mean(_copies("independent"), TARGET[estimator])
    se = est.std(0) / R**0.5
    assert g.abs().max() > 10 * se.max(), "the check would be vacuous"
    z = _max_z(est, g)
    assert z <= Z_CRIT, f"{estimator}: max |z| = {z:.2f} > {Z_CRIT:.2f}"


@pytest.mark.parametrize("estimator", ESTIMATORS)
def test_mean_with_inexact_beliefs_is_not_the_true_gradient(estimator):
    # The unbiasedness lemma (lem_unb) does not apply: biased for nabla_i u_i ...
    est = _estimates(estimator)
    z = _max_z(est, true_gradient(_theta()))
    assert z > Z_CRIT, f"{estimator}: max |z| = {z:.2f} against nabla_i u_i"
    # ... nor is it the gradient holder i would compute if its beliefs were the truth.
    w = _copies("independent")
    believed = torch.stack([true_gradient(w[h])[h] for h in range(N)])
    z = _max_z(est, believed)
    assert z > Z_CRIT, f"{estimator}: max |z| = {z:.2f} against holder i's believed gradient"


def test_q_and_advantage_estimate_different_vectors():
    w = _copies("independent")
    g_q, g_adv = exact_mean(w, "q"), exact_mean(w, "advantage")
    rel = _rel(g_q, g_adv)
    print(f"relative difference of the Q and advantage means: {rel:.3f}")
    assert rel > 0.3, rel
    # With exact beliefs the baseline cancels and they coincide.
    torch.testing.assert_close(
        exact_mean(_copies("exact"), "q"), exact_mean(_copies("exact"), "advantage")
    )
