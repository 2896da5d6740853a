"""Random horizons and the two-horizon collector (Algorithm ``alg_est_PG``)."""

from __future__ import annotations

from statistics import NormalDist

import pytest
import torch
from torch import nn
from torchrl.envs.utils import ExplorationType, set_exploration_type

from netpg_torchrl.collectors import TwoHorizonCollector, check_gamma, lanes_for, sample_geometric
from netpg_torchrl.envs import NewsvendorEnv, newsvendor_step
from netpg_torchrl.modules import (
    CoupledCategoricalHead,
    CoupledPolicy,
    InventoryLinearFeatures,
    make_belief_copies,
    paper_parameters,
)

N = 3
GAME = dict(demand=1.0, opportunity_cost=0.3, inventory_cost=0.1)
INV_KEY = ("agents", "inventory")


def _gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _bonferroni_z(n_tests: int, alpha: float = 1e-3) -> float:
    """Two-sided normal threshold with family-wise error ``alpha`` over ``n_tests``."""
    return NormalDist().inv_cdf(1 - alpha / (2 * n_tests))


# -------------------------------------------------------------------- horizons
@pytest.mark.parametrize("q", [0.6, 0.8**0.5])
def test_sample_geometric_pmf_mean_and_survival(q):
    m = 200_000
    t = sample_geometric(q, (m,), generator=_gen(1))
    assert t.dtype == torch.int64 and t.shape == (m,)
    assert t.min().item() == 0, "the support starts at 0"
    ks = range(8)
    z = _bonferroni_z(2 * len(ks) + 1)
    for k in ks:
        for event, p in [(t == k, q**k * (1 - q)), (t >= k, q**k)]:
            freq = event.double().mean().item()
            assert abs(freq - p) <= z * (p * (1 - p) / m) ** 0.5, (k, freq, p)
    mean, var = q / (1 - q), q / (1 - q) ** 2
    assert abs(t.double().mean().item() - mean) <= z * (var / m) ** 0.5


def test_sample_geometric_uses_only_its_generator():
    torch.manual_seed(0)
    state = torch.get_rng_state()
    a = sample_geometric(0.7, (4, 5), generator=_gen(2))
    assert torch.equal(torch.get_rng_state(), state)
    assert a.shape == (4, 5)
    assert torch.equal(a, sample_geometric(0.7, (4, 5), generator=_gen(2)))
    assert not torch.equal(a, sample_geometric(0.7, (4, 5), generator=_gen(3)))


@pytest.mark.parametrize("q", [0.0, 1.0, -0.2, 1.5])
def test_sample_geometric_bad_continue_prob(q):
    with pytest.raises(ValueError, match=f"continue_prob={q} must lie in"):
        sample_geometric(q, (3,), generator=_gen())


@pytest.mark.parametrize("gamma", [0.0, 1.0, -0.5, 2.0])
def test_check_gamma_rejects(gamma):
    with pytest.raises(ValueError, match=f"gamma={gamma} must lie in the open interval"):
        check_gamma(gamma)


def test_check_gamma_accepts_and_casts():
    assert check_gamma(0.95) == 0.95 and isinstance(check_gamma(1 / 2), float)


def test_lanes_for():
    assert [lanes_for(e) for e in ("q", "advantage", "td")] == [1, 2, 3]
    with pytest.raises(ValueError, match="estimator='mc' is not one of"):
        lanes_for("mc")


# ------------------------------------------------------------------- collector
def _copies(r: int, seed: int = 0):
    # std 1 so the argmax actions depend on the inventories; independent beliefs
    # so each agent's view differs.
    p = paper_parameters(r, N, std=1.0, generator=_gen(seed), dtype=torch.float64)
    return make_belief_copies(p, init="independent", scale=1.0, generator=_gen(seed + 1))


def _policy(copies, seed: int = 2) -> CoupledPolicy:
    head = CoupledCategoricalHead(copies, features=InventoryLinearFeatures())
    return CoupledPolicy(head, observation_key=INV_KEY, generator=_gen(seed))


def _env(r: int, estimator: str, **kw) -> NewsvendorEnv:
    return NewsvendorEnv(
        n_agents=N, batch_size=[r, lanes_for(estimator)], seed=0, dtype=torch.float64, **GAME, **kw
    )


def _slow_greedy_action(theta: torch.Tensor, inv: torch.Tensor) -> torch.Tensor:
    """Argmax of eq. ``eq_policy`` for every agent ``i`` under its own copies ``theta[i]``."""
    actions = []
    for i in range(N):
        x = [theta[i, j, :, 0] + theta[i, j, :, 1] * inv[j] for j in range(N)]
        others = sum(torch.exp(x[j]) for j in range(N) if j != i) / (N - 1)
        actions.append(int(torch.argmax(x[i] - torch.log(others))))
    return torch.tensor(actions)


def _replay(theta, inv, phase, n_steps, actions=None):
    """``n_steps`` newsvendor steps from ``(inv, phase)``: states, actions, rewards."""
    states, acts, rewards = [], [], []
    for t in range(n_steps):
        a = _slow_greedy_action(theta, inv) if actions is None else actions[t]
        states.append((inv, phase))
        acts.append(a)
        r, inv, phase = newsvendor_step(inv, phase, a, **GAME)
        rewards.append(float(r))
    return states, acts, rewards


def _discounted(rewards, gamma: float) -> float:
    """``sum_k gamma^{k/2} r_k`` (eq. ``eq_r_info``), the list already cut at ``T2``."""
    return sum(gamma ** (k / 2) * r for k, r in enumerate(rewards))


@pytest.mark.parametrize("estimator", ["q", "advantage", "td"])
def test_deterministic_policy_matches_slow_replay(estimator):
    r_, gamma = 12, 0.8
    copies = _copies(r_)
    col = TwoHorizonCollector(
        _env(r_, estimator), _policy(copies), gamma=gamma, estimator=estimator, generator=_gen(3)
    )
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        batch = col.collect()
    assert batch.batch_size == (r_,)
    assert batch["T2"].shape == (r_, lanes_for(estimator))
    assert batch["valid"].all()
    theta = copies["theta"]
    start0 = (torch.full((N,), 1.0, dtype=torch.float64), torch.tensor(0))
    for r in range(r_):
        t1, t2 = int(batch["T1"][r]), batch["T2"][r].tolist()
        states, acts, rewards = _replay(theta[r], *start0, t1 + max(t2[0], 1) + 1)
        q = _discounted(rewards[t1 : t1 + t2[0] + 1], gamma)
        got = batch["agents", "q_value"][r]
        assert got.shape == (N, 1)
        torch.testing.assert_close(got, torch.full((N, 1), q, dtype=torch.float64))
        torch.testing.assert_close(
            batch["agents", "reward_T1"][r], torch.full((N, 1), rewards[t1], dtype=torch.float64)
        )
        torch.testing.assert_close(batch[INV_KEY][r], states[t1][0].unsqueeze(-1))
        assert torch.equal(batch["agents", "action"][r], acts[t1])
        if estimator != "q":  # lane 1 restarts at s_T1 with fresh actions
            _, _, rv = _replay(theta[r], *states[t1], t2[1] + 1)
            torch.testing.assert_close(
                batch["agents", "value"][r],
                torch.full((N, 1), _discounted(rv, gamma), dtype=torch.float64),
            )
        if estimator == "td":  # lane 2 restarts at s_{T1+1}
            _, _, rn = _replay(theta[r], *states[t1 + 1], t2[2] + 1)
            torch.testing.assert_close(
                batch["agents", "next_value"][r],
                torch.full((N, 1), _discounted(rn, gamma), dtype=torch.float64),
            )
    offset = torch.tensor([0, 0, 1][: lanes_for(estimator)])
    last = int((batch["T1"].unsqueeze(-1) + offset + batch["T2"]).max())
    assert (batch["env_steps"] == (last + 1) * lanes_for(estimator)).all()
    expected_keys = {"q": set(), "advantage": {"value"}, "td": {"value", "next_value"}}
    got_keys = set(batch["agents"].keys()) - {"q_value", "reward_T1", "inventory", "action"}
    assert got_keys == expected_keys[estimator]


class _Recorder(nn.Module):
    """Wraps a policy and records every lane's state and action at every step."""

    def __init__(self, policy):
        super().__init__()
        self.policy = policy
        self.in_keys = policy.in_keys
        self.action_key = policy.action_key
        self.log = []

    def forward(self, td):
        td = self.policy(td)
        self.log.append(td.select("inventory", "phase", ("agents", "action")).clone())
        return td


def test_value_lanes_restart_at_s_T1_and_s_T1_plus_1_stochastic_replay():
    r_, gamma = 16, 0.7
    copies = _copies(r_, seed=5)
    rec = _Recorder(_policy(copies, seed=6))
    col = TwoHorizonCollector(_env(r_, "td"), rec, gamma=gamma, estimator="td", generator=_gen(7))
    batch = col.collect()
    log = rec.log
    for r in range(r_):
        t1, t2 = int(batch["T1"][r]), batch["T2"][r].tolist()
        for lane, start in [(1, t1), (2, t1 + 1)]:
            for key in ("inventory", "phase"):
                assert torch.equal(log[start][key][r, lane], log[start][key][r, 0]), (r, lane)
        # replaying the recorded (stochastic) actions reproduces every lane's sums
        for lane, start, name in [(0, t1, "q_value"), (1, t1, "value"), (2, t1 + 1, "next_value")]:
            inv, phase = log[start]["inventory"][r, lane], log[start]["phase"][r, lane]
            acts = [log[start + k]["agents", "action"][r, lane] for k in range(t2[lane] + 1)]
            states, _, rewards = _replay(None, inv, phase, len(acts), actions=acts)
            for k, (s, _) in enumerate(states):  # the lane followed the dynamics
                torch.testing.assert_close(log[start + k]["inventory"][r, lane], s)
            expected = torch.full((N, 1), _discounted(rewards, gamma), dtype=torch.float64)
            torch.testing.assert_close(batch["agents", name][r], expected)
        # the saved score inputs are lane 0's at T1
        assert torch.equal(batch["agents", "action"][r], log[t1]["agents", "action"][r, 0])
        torch.testing.assert_close(batch[INV_KEY][r], log[t1]["inventory"][r, 0].unsqueeze(-1))


def _truncating_collector(truncation: str, max_steps: int | None = 3, estimator: str = "q"):
    r_ = 64
    return TwoHorizonCollector(
        _env(r_, estimator, max_steps=max_steps),
        _policy(_copies(r_, seed=8)),
        gamma=0.8,
        estimator=estimator,
        generator=_gen(9),
        truncation=truncation,
    )


def _collect_deterministic(col):
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        return col.collect()


def test_truncated_main_lane_naive_terminate_gives_invalid_rows_and_stops_accumulating():
    r_, gamma, max_steps = 64, 0.8, 3
    copies = _copies(r_, seed=8)
    col = _truncating_collector("terminate")
    with pytest.warns(UserWarning, match=r"NewsvendorEnv\(max_steps=3\).*truncation='terminate'"):
        batch = _collect_deterministic(col)
    t1, t2 = batch["T1"], batch["T2"][:, 0]
    assert torch.equal(batch["valid"], t1 < max_steps)
    assert batch["valid"].any() and (~batch["valid"]).any(), "pick seeds that hit both cases"
    # cut: no s_T1, or the Q window needed steps past the limit
    assert torch.equal(batch["cut"], t1 + t2 >= max_steps)
    assert (batch["cut"] & batch["valid"]).any(), "some cut returns are used as if complete"
    start0 = (torch.full((N,), 1.0, dtype=torch.float64), torch.tensor(0))
    for r in range(r_):
        t1r, t2r = int(t1[r]), int(t2[r])
        _, _, rewards = _replay(copies["theta"][r], *start0, max_steps)
        # rewards after the truncating step (t >= max_steps) are not accumulated
        q = _discounted(rewards[t1r : min(t1r + t2r + 1, max_steps)], gamma)
        torch.testing.assert_close(
            batch["agents", "q_value"][r], torch.full((N, 1), q, dtype=torch.float64)
        )


@pytest.mark.parametrize("estimator", ["q", "advantage", "td"])
def test_truncation_continue_equals_the_env_without_a_time_limit(estimator):
    # Newsvendor: reset-to-state restarts step_count only, so continuing a truncated
    # lane from its own state is the untruncated process, step for step.
    col = _truncating_collector("auto", estimator=estimator)
    assert col.truncation == "auto" and col.truncation_plan.continue_lanes
    batch = _collect_deterministic(col)
    ref = _collect_deterministic(_truncating_collector("auto", None, estimator))
    assert batch["T1"].max() > 3, "the limit must bite"
    assert batch["valid"].all() and not batch["cut"].any()
    for key in ("q_value", "value", "next_value", "reward_T1"):
        if key in ref["agents"].keys():
            torch.testing.assert_close(batch["agents", key], ref["agents", key])
    torch.testing.assert_close(batch[INV_KEY], ref[INV_KEY])


@pytest.mark.parametrize("estimator", ["q", "td"])
def test_truncation_drop_marks_every_cut_sample_invalid(estimator):
    max_steps = 3
    col = _truncating_collector("drop", max_steps, estimator)
    with pytest.warns(UserWarning, match="truncation='drop' dropped the cut samples"):
        batch = _collect_deterministic(col)
    t1, t2 = batch["T1"], batch["T2"]
    offset = torch.tensor([0, 0, 1][: lanes_for(estimator)])
    need = (t1.unsqueeze(-1) + offset + t2).max(-1).values  # the last step any window needs
    if estimator == "td":  # the main lane must also reach s_{T1+1}
        need = torch.maximum(need, t1 + 1)
    # every lane starts (or restarts) with step_count <= its start time, so a window
    # is cut exactly when it needs a step at or past the first truncation at step 3
    expected_cut = need >= max_steps
    if estimator == "td":  # value lanes are restarted with step_count 0: they fit longer
        restart = t1.unsqueeze(-1) + offset
        lane_need = (restart + t2)[:, 1:] - restart[:, 1:]  # steps after the restart
        main_cut = torch.maximum(t1 + t2[:, 0], t1 + 1) >= max_steps
        expected_cut = main_cut | (lane_need >= max_steps).any(-1)
    assert torch.equal(batch["cut"], expected_cut)
    assert batch["cut"].any() and (~batch["cut"]).any()
    assert torch.equal(batch["valid"], ~batch["cut"])


def test_truncation_warns_once_per_collector():
    col = _truncating_collector("drop")
    with pytest.warns(UserWarning, match="were invalid or cut short"):
        _collect_deterministic(col)
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        _collect_deterministic(col)


def test_truncation_bad_name_and_unsupported_modes():
    with pytest.raises(ValueError, match="truncation='cut' is not one of"):
        _truncating_collector("cut")
    with pytest.raises(ValueError, match="truncation='extend' raises TorchRL StepCounter"):
        _truncating_collector("extend")
    env = _NoSetState(n_agents=N, batch_size=[4, 1], seed=0, max_steps=3)
    with pytest.raises(ValueError, match="truncation='continue' resets a truncated lane"):
        TwoHorizonCollector(
            env, _policy(_copies(4)), gamma=0.9, estimator="q", truncation="continue"
        )


def test_collect_is_reproducible_from_generators():
    def run(seed):
        copies = _copies(8)
        col = TwoHorizonCollector(
            _env(8, "advantage"),
            _policy(copies, seed),
            gamma=0.8,
            estimator="advantage",
            generator=_gen(seed),
        )
        return col.collect()

    torch.manual_seed(0)
    state = torch.get_rng_state()
    a, b, c = run(1), run(1), run(2)
    assert torch.equal(torch.get_rng_state(), state)
    assert (a == b).all()
    assert not torch.equal(a["T1"], c["T1"])
    assert next(
        iter(
            TwoHorizonCollector(
                _env(8, "q"), _policy(_copies(8)), gamma=0.8, estimator="q", generator=_gen(1)
            )
        )
    ).batch_size == (8,)


# ---------------------------------------------------------------------- errors
class _NoSetState(NewsvendorEnv):
    _supports_set_state = False


class _NoStateKeys(NewsvendorEnv):
    state_keys = ()


@pytest.mark.parametrize("batch_size", [[4, 1], [4, 3], []])
def test_env_batch_must_end_with_lanes(batch_size):
    env = NewsvendorEnv(n_agents=N, batch_size=batch_size, seed=0)
    with pytest.raises(ValueError, match=r"must end with the 2 rollout lane\(s\) the 'advantage'"):
        TwoHorizonCollector(env, _policy(_copies(4)), gamma=0.9, estimator="advantage")


@pytest.mark.parametrize("estimator", ["advantage", "td"])
def test_value_lanes_need_set_state(estimator):
    env = _NoSetState(n_agents=N, batch_size=[4, lanes_for(estimator)], seed=0)
    with pytest.raises(ValueError, match="_NoSetState cannot be reset to a state"):
        TwoHorizonCollector(env, _policy(_copies(4)), gamma=0.9, estimator=estimator)
    # the Q estimator needs no reset-to-state
    TwoHorizonCollector(
        _NoSetState(n_agents=N, batch_size=[4, 1], seed=0),
        _policy(_copies(4)),
        gamma=0.9,
        estimator="q",
    )


def test_value_lanes_need_state_keys():
    env = _NoStateKeys(n_agents=N, batch_size=[4, 2], seed=0)
    with pytest.raises(ValueError, match="does not say which keys hold its state"):
        TwoHorizonCollector(env, _policy(_copies(4)), gamma=0.9, estimator="advantage")


def test_bad_estimator_name():
    env = NewsvendorEnv(n_agents=N, batch_size=[4, 2], seed=0)
    with pytest.raises(ValueError, match="estimator='adv' is not one of"):
        TwoHorizonCollector(env, _policy(_copies(4)), gamma=0.9, estimator="adv")


@pytest.mark.parametrize("gamma", [0.0, 1.0, 1.2])
def test_bad_gamma(gamma):
    env = NewsvendorEnv(n_agents=N, batch_size=[4, 1], seed=0)
    with pytest.raises(ValueError, match=f"gamma={gamma} must lie"):
        TwoHorizonCollector(env, _policy(_copies(4)), gamma=gamma, estimator="q")


def test_max_steps_guard():
    env = _env(64, "q")
    col = TwoHorizonCollector(
        env, _policy(_copies(64)), gamma=0.95, estimator="q", generator=_gen(0), max_steps=2
    )
    with pytest.raises(RuntimeError, match="exceeds max_steps=2"):
        col.collect()


def test_value_lane_that_terminated_before_its_restart_counts_again():
    """Regression: lane 1 acts (and may terminate) from t = 0; restarted at s_T1 it must sum again."""
    from netpg_torchrl.collectors import TwoHorizonCollector
    from netpg_torchrl.envs import NewsvendorEnv
    from netpg_torchrl.modules import (
        CoupledCategoricalHead,
        CoupledPolicy,
        InventoryLinearFeatures,
        make_belief_copies,
        paper_parameters,
    )

    class Terminating(NewsvendorEnv):
        def _step(self, td):
            out = super()._step(td)
            term = (td["agents", "action"] == td["phase"].unsqueeze(-1)).sum(-1, keepdim=True) >= 3
            out.set("terminated", term)
            out.set("done", term | out["truncated"])
            return out

    R, N = 200, 3
    params = paper_parameters(R, N, std=1.0, generator=torch.Generator().manual_seed(0))
    head = CoupledCategoricalHead(
        make_belief_copies(params, init="exact"), features=InventoryLinearFeatures()
    )
    policy = CoupledPolicy(
        head, observation_key=("agents", "inventory"), generator=torch.Generator().manual_seed(2)
    )
    log = []

    class Recorder(torch.nn.Module):
        in_keys, action_key = policy.in_keys, policy.action_key

        def forward(self, td):
            td = policy(td)
            log.append(((td["agents", "action"] == td["phase"].unsqueeze(-1)).sum(-1) >= 3).clone())
            return td

    env = Terminating(n_agents=N, batch_size=[R, 2], seed=0, initial_inventory=0.0)
    col = TwoHorizonCollector(
        env,
        Recorder(),
        gamma=0.9,
        estimator="advantage",
        generator=torch.Generator().manual_seed(3),
    )
    b = col.collect()
    t1 = b["T1"]
    died_early = torch.stack([log[t][:, 1] & (t < t1) for t in range(len(log))]).any(0) & b["valid"]
    assert died_early.sum() >= 5  # the scenario happens
    values = b["agents", "value"][died_early, 0, 0]
    assert (
        values != 0
    ).all()  # every such lane summed its rollout from s_T1 (costs are never 0 here)
