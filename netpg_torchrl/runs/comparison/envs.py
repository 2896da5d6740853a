"""The compared envs (newsvendor, VMAS balance): factories and the yardstick's reference policies."""

from __future__ import annotations

from dataclasses import asdict

import torch

from netpg_torchrl.envs.newsvendor import NewsvendorEnv
from netpg_torchrl.envs.newsvendor_math import NewsvendorParams, newsvendor_step
from netpg_torchrl.evaluation import evaluate_team_value
from netpg_torchrl.runs.comparison.settings import EnvBudget

__all__ = [
    "NEWSVENDOR",
    "BalanceHeuristic",
    "balance_fn",
    "balance_references",
    "newsvendor_references",
    "nv_dropin_fn",
    "nv_eval_fn",
    "nv_optimal_value",
    "nv_train_fn",
    "references",
]

#: The paper's game: ``N=5, D=1, c_o=0.3, c_s=0.1, s_0=1``.
NEWSVENDOR = NewsvendorParams()


def nv_train_fn(*, n_envs: int, seed: int) -> NewsvendorEnv:
    """PPO's training env: episodes truncated at 100 steps (GAE bootstraps on truncation)."""
    return NewsvendorEnv(max_steps=100, batch_size=[n_envs], seed=seed, **asdict(NEWSVENDOR))


def nv_eval_fn(batch_shape: tuple[int, ...] | None = None):
    """The evaluation env factory (no truncation: the horizon cuts the episodes)."""

    def fn(*, n_envs: int, seed: int) -> NewsvendorEnv:
        shape = [n_envs] if batch_shape is None else list(batch_shape)
        return NewsvendorEnv(max_steps=None, batch_size=shape, seed=seed, **asdict(NEWSVENDOR))

    return fn


def nv_dropin_fn(*, batch_size, seed: int) -> NewsvendorEnv:
    """The drop-in NetPG's newsvendor factory, for training and evaluation alike.

    ``batch_size=`` convention (:func:`~netpg_torchrl.envs.batching.make_batched_env`
    builds the final ``[R, L]`` batch in one env, which keeps reset-to-state, so the
    paper's advantage estimator runs); no truncation, as the evaluation env.
    """
    return NewsvendorEnv(max_steps=None, batch_size=list(batch_size), seed=seed,
                         **asdict(NEWSVENDOR))  # fmt: skip


def nv_optimal_value(gamma: float, horizon: int) -> float:
    """Value of the permutation policy (agent i supplies at phase i), the optimum.

    From ``s_0 = 1``: at step ``t < N`` exactly agent ``t`` supplies and empties its unit
    stock, the ``N - 1 - t`` agents who have not supplied yet still hold one unit each;
    afterwards every phase is served by its owner with nothing left over: reward 0.
    No policy can beat it: the opportunity cost is 0 and the stock of agent ``j`` can
    only drop by supplying alone, which uses a phase.
    """
    n = NEWSVENDOR.n_agents
    inv, phase, total = torch.ones(n), torch.tensor(0), 0.0
    for t in range(horizon):
        r, inv, phase = newsvendor_step(inv, phase, torch.arange(n), **NEWSVENDOR.step_kwargs())
        total += gamma**t * float(r)
    by_hand = sum(
        -NEWSVENDOR.inventory_cost / n * (n - 1 - t) * gamma**t for t in range(min(n, horizon))
    )
    assert abs(total - by_hand) < 1e-6, (total, by_hand)
    return total


def _permutation_policy(td):
    n = NEWSVENDOR.n_agents
    return td.set(("agents", "action"), torch.arange(n).expand(*td.batch_size, n))


def _estimate(label: str, est) -> dict:
    return {"label": label, "mean": est.mean, "ci_low": est.ci_low, "ci_high": est.ci_high}


def newsvendor_references(budget: EnvBudget) -> dict[str, dict]:
    """The uniform random policy (Monte Carlo) and the optimum (exact and Monte Carlo)."""
    kw = dict(
        n_episodes=budget.eval_episodes,
        horizon=budget.horizon,
        gamma=budget.gamma,
        seed=budget.eval_seed,
    )
    rnd = evaluate_team_value(nv_eval_fn(), None, **kw)
    perm = evaluate_team_value(nv_eval_fn(), _permutation_policy, **kw)
    exact = nv_optimal_value(budget.gamma, budget.horizon)
    return {
        "random": _estimate("uniform random policy", rnd),
        "optimal": {
            "label": "optimal permutation policy (exact)",
            "mean": exact,
            "monte_carlo": perm.mean,
        },
    }


def balance_fn(max_steps: int, n_agents: int):
    """VMAS ``balance`` factory (continuous actions), for training and evaluation alike."""

    def fn(*, n_envs: int, seed: int):
        from torchrl.envs import VmasEnv

        return VmasEnv("balance", num_envs=n_envs, continuous_actions=True,
                       max_steps=max_steps, n_agents=n_agents, seed=seed)  # fmt: skip

    return fn


class BalanceHeuristic:
    """VMAS's own ``balance`` heuristic (push the package up), as a TorchRL policy."""

    def __init__(self, n_agents: int, u_range: float = 1.0):
        from vmas.scenarios.balance import HeuristicPolicy

        self.h = HeuristicPolicy(continuous_action=True)
        self.n, self.u = n_agents, u_range

    def __call__(self, td):
        obs = td.get(("agents", "observation"))  # [B, N, obs]
        flat = obs.reshape(-1, self.n, obs.shape[-1])
        act = torch.stack([self.h.compute_action(flat[:, i], self.u) for i in range(self.n)], 1)
        return td.set(("agents", "action"), act.reshape(*obs.shape[:-1], act.shape[-1]))


def balance_references(budget: EnvBudget, *, max_steps: int, n_agents: int) -> dict[str, dict]:
    """The uniform random policy and VMAS's heuristic (optional: an error is recorded)."""
    fn = balance_fn(max_steps, n_agents)
    kw = dict(n_episodes=budget.eval_episodes, horizon=budget.horizon, gamma=budget.gamma,
              seed=budget.eval_seed)  # fmt: skip
    out = {"random": _estimate("uniform random policy", evaluate_team_value(fn, None, **kw))}
    label = "VMAS balance HeuristicPolicy"
    try:
        out["heuristic"] = _estimate(
            label, evaluate_team_value(fn, BalanceHeuristic(n_agents), **kw)
        )
    except Exception as exc:  # noqa: BLE001 - a reference line is optional
        out["heuristic"] = {"label": label, "error": repr(exc)}
    return out


def references(settings, env: str) -> dict[str, dict]:
    """The reference lines of ``env`` under its yardstick (``settings``: ``ComparisonSettings``)."""
    budget = settings.budget(env)
    if env == "newsvendor":
        return newsvendor_references(budget)
    return balance_references(
        budget, max_steps=settings.balance_max_steps, n_agents=settings.balance_agents
    )
