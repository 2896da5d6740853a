"""Sample-only acting (``CoupledPolicy(return_log_prob=False)`` / ``policy.sample``).

The sample-only path must draw ``torch.equal`` actions and move the generator exactly
as the full path, for every head, through a whole collection and a whole trainer step.
"""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.envs.utils import ExplorationType, set_exploration_type

from netpg_torchrl.modules import (
    CoupledCategoricalHead,
    CoupledGaussianHead,
    CoupledPolicy,
    InventoryLinearFeatures,
    MLPFeatures,
    make_belief_copies,
    paper_parameters,
    stack_module_params,
)
from netpg_torchrl.modules.from_specs import EncodedActionHead

R, L, N, K, D_OBS, A = 3, 2, 4, 5, 6, 2
INV_KEY = ("agents", "inventory")
OBS_KEY = ("agents", "observation")
ACTION_KEY = ("agents", "action")
STEPS = 40


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _net(n_out: int) -> nn.Module:
    return nn.Sequential(nn.Linear(D_OBS, 8), nn.Tanh(), nn.Linear(8, n_out))


def _mlp_copies(n_out: int, seed: int) -> TensorDict:
    torch.manual_seed(seed)  # test-only: nn.Linear init; the package never seeds globally
    nets = stack_module_params([_net(n_out) for _ in range(R * N)]).reshape(R, N)
    return make_belief_copies(nets, init="independent", scale=0.7, generator=_gen(seed + 1))


def _paper_head(coupled: bool) -> CoupledCategoricalHead:
    p = paper_parameters(R, N, n_actions=K, std=1.0, generator=_gen(0))
    copies = make_belief_copies(p, init="independent", scale=1.0, generator=_gen(1))
    return CoupledCategoricalHead(copies, features=InventoryLinearFeatures(), coupled=coupled)


def _mlp_head(coupled: bool) -> CoupledCategoricalHead:
    return CoupledCategoricalHead(_mlp_copies(K, 2), features=MLPFeatures(_net(K)), coupled=coupled)


def _gaussian_head(coupled: bool, bounded: bool, bounds: bool = False) -> CoupledGaussianHead:
    log_std = 0.3 * torch.randn(R, N, N, A, generator=_gen(4)) - 0.5
    copies = TensorDict({"net": _mlp_copies(A, 3), "log_std": log_std}, batch_size=[R, N, N])
    kw = {"low": torch.tensor([-1.0, -2.0]), "high": torch.tensor([1.0, 0.5])} if bounded else {}
    if bounds:
        kw.update(loc_bound=0.5, log_std_bounds=(-0.8, -0.3))
    return CoupledGaussianHead(copies, features=MLPFeatures(_net(A)), coupled=coupled, **kw)


#: name -> (head factory, observation key, observation factory from a generator)
HEADS = {
    "paper_coupled": (lambda: _paper_head(True), INV_KEY, None),
    "paper_independent": (lambda: _paper_head(False), INV_KEY, None),
    "mlp_coupled": (lambda: _mlp_head(True), OBS_KEY, None),
    "mlp_independent": (lambda: _mlp_head(False), OBS_KEY, None),
    "gauss_coupled": (lambda: _gaussian_head(True, False), OBS_KEY, None),
    "gauss_independent": (lambda: _gaussian_head(False, False), OBS_KEY, None),
    "gauss_bounded_coupled": (lambda: _gaussian_head(True, True), OBS_KEY, None),
    "gauss_bounded_independent": (lambda: _gaussian_head(False, True), OBS_KEY, None),
    "gauss_bounded_clamped": (lambda: _gaussian_head(True, True, bounds=True), OBS_KEY, None),
}


def _obs_td(key, g: torch.Generator) -> TensorDict:
    if key == INV_KEY:
        x = 2.0 * torch.rand(R, L, N, 1, generator=g)
    else:
        x = torch.randn(R, L, N, D_OBS, generator=g)
    return TensorDict({key: x}, batch_size=[R, L])


def _pair(name: str, seed: int = 7, fast_seed: int | None = None):
    """A full policy and a sample-only one over the same head, generators from one seed."""
    make, key, _ = HEADS[name]
    head = make()
    full = CoupledPolicy(head, observation_key=key, generator=_gen(seed))
    fast = CoupledPolicy(
        head,
        observation_key=key,
        generator=_gen(seed if fast_seed is None else fast_seed),
        return_log_prob=False,
    )
    return full, fast, key


def _run(full, fast, key, *, via_sample: bool = False):
    """``STEPS`` steps on fresh observations: every action of both policies, and whether
    the two generators agreed after every step."""
    g = _gen(99)
    acts_full, acts_fast, same_state = [], [], []
    with torch.no_grad():
        for _ in range(STEPS):
            td = _obs_td(key, g)
            a = full(td.clone())[ACTION_KEY]
            b = (fast.sample if via_sample else fast)(td.clone())[ACTION_KEY]
            acts_full.append(a)
            acts_fast.append(b)
            same_state.append(torch.equal(full.generator.get_state(), fast.generator.get_state()))
    return torch.stack(acts_full), torch.stack(acts_fast), same_state


@pytest.mark.parametrize("name", list(HEADS))
def test_sample_only_draws_the_same_actions_and_moves_the_generator_identically(name):
    full, fast, key = _pair(name)
    a, b, same_state = _run(full, fast, key)
    assert torch.equal(a, b)
    assert all(same_state)
    # the comparison is not vacuous: the joint action changes from step to step
    assert torch.unique(a.flatten(1), dim=0).shape[0] > STEPS // 2
    # policy.sample on a default (full) policy is the same path
    full2, fast2, _ = _pair(name)
    fast2.return_log_prob = True
    a2, b2, same2 = _run(full2, fast2, key, via_sample=True)
    assert torch.equal(a2, b2) and all(same2)


@pytest.mark.parametrize("name", ["paper_coupled", "gauss_bounded_coupled"])
def test_negative_control_another_stream_or_an_extra_draw_is_detected(name):
    # a different generator seed: the actions differ (so equality above can fail)
    full, fast, key = _pair(name, fast_seed=8)
    a, b, same_state = _run(full, fast, key)
    assert not torch.equal(a, b)
    assert not any(same_state)
    # one extra uniform on the sample-only side: the generator states part ways
    full, fast, key = _pair(name)
    td = _obs_td(key, _gen(0))
    with torch.no_grad():
        full(td.clone())
        fast(td.clone())
        torch.rand(1, generator=fast.generator)
    assert not torch.equal(full.generator.get_state(), fast.generator.get_state())


@pytest.mark.parametrize("name", ["paper_coupled", "mlp_independent", "gauss_bounded_coupled"])
def test_sample_only_writes_only_the_action(name):
    full, fast, key = _pair(name)
    td = _obs_td(key, _gen(0))
    out_fast = fast(td.clone())
    assert fast.out_keys == [ACTION_KEY]
    assert set(out_fast.keys(True, True)) == {key, ACTION_KEY}
    # the default is unchanged: action, log-prob and the head's distribution parameters
    out_full = full(td.clone())
    extras = [("agents", n) for n in full.head.extra_outputs]
    assert full.return_log_prob is True
    assert full.out_keys == [ACTION_KEY, ("agents", "action_log_prob"), *extras]
    assert set(out_full.keys(True, True)) == {key, *full.out_keys}
    # the flag can be flipped on a built policy, and out_keys follow it
    full.return_log_prob = False
    assert full.out_keys == [ACTION_KEY]
    assert set(full(td.clone()).keys(True, True)) == {key, ACTION_KEY}
    full.return_log_prob = True
    assert full.out_keys == [ACTION_KEY, ("agents", "action_log_prob"), *extras]


def test_return_log_prob_must_be_a_bool():
    with pytest.raises(TypeError, match=r"return_log_prob=1 must be a bool"):
        CoupledPolicy(_paper_head(True), observation_key=INV_KEY, return_log_prob=1)


@pytest.mark.parametrize("name", ["paper_coupled", "mlp_coupled", "gauss_bounded_coupled"])
def test_deterministic_exploration_takes_the_mode_on_both_paths(name):
    full, fast, key = _pair(name)
    td = _obs_td(key, _gen(0))
    before = fast.generator.get_state()
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        a = full(td.clone())[ACTION_KEY]
        b = fast(td.clone())[ACTION_KEY]
        c = fast.sample(td.clone())[ACTION_KEY]
    assert torch.equal(a, b) and torch.equal(a, c)
    assert torch.equal(fast.generator.get_state(), before)  # the mode draws nothing
    with torch.no_grad():
        d = fast(td.clone())[ACTION_KEY]  # RANDOM again: a draw, not the mode
    assert not torch.equal(d, a)


def test_head_sample_equals_act_action():
    for name in HEADS:
        head = HEADS[name][0]()
        obs = _obs_td(HEADS[name][1], _gen(5)).get(HEADS[name][1])
        with torch.no_grad():
            g1, g2 = _gen(3), _gen(3)
            assert torch.equal(head.act(obs, g1)["action"], head.sample(obs, g2)), name
            assert torch.equal(g1.get_state(), g2.get_state()), name


class _ActOnly(nn.Module):
    """A head with ``act`` but no ``sample``: what CoupledPolicy must still serve."""

    extra_outputs = ("logits",)

    def __init__(self, head: CoupledCategoricalHead):
        super().__init__()
        self.inner = head
        self.n_agents, self.replication_shape = head.n_agents, head.replication_shape

    def act(self, obs, generator, deterministic=False):
        return self.inner.act(obs, generator, deterministic)


def test_head_without_sample_falls_back_to_act():
    head = _ActOnly(_paper_head(True))
    assert not hasattr(head, "sample")
    full = CoupledPolicy(head, observation_key=INV_KEY, generator=_gen(7))
    fast = CoupledPolicy(head, observation_key=INV_KEY, generator=_gen(7), return_log_prob=False)
    a, b, same_state = _run(full, fast, INV_KEY)
    assert torch.equal(a, b) and all(same_state)
    assert set(fast(_obs_td(INV_KEY, _gen(0))).keys(True, True)) == {INV_KEY, ACTION_KEY}


def test_encoded_action_head_is_served_bit_identically():
    # from_specs' one-hot actions (through its own sample() if it has one, else act())
    head = EncodedActionHead(_paper_head(True), kind="one_hot", n_actions=K, dtype=torch.float32)
    full = CoupledPolicy(head, observation_key=INV_KEY, generator=_gen(7))
    fast = CoupledPolicy(head, observation_key=INV_KEY, generator=_gen(7), return_log_prob=False)
    a, b, same_state = _run(full, fast, INV_KEY)
    assert a.shape[-1] == K and torch.equal(a, b) and all(same_state)


# ------------------------------------------------------------- end to end
def test_collection_is_bit_identical_with_a_sample_only_policy():
    from netpg_torchrl.collectors import TwoHorizonCollector, lanes_for
    from netpg_torchrl.envs import NewsvendorEnv

    def build(return_log_prob: bool):
        p = paper_parameters(R, N, std=1.0, generator=_gen(0))  # K = N: the slots
        copies = make_belief_copies(p, init="independent", scale=1.0, generator=_gen(1))
        head = CoupledCategoricalHead(copies, features=InventoryLinearFeatures())
        policy = CoupledPolicy(
            head, observation_key=INV_KEY, generator=_gen(2), return_log_prob=return_log_prob
        )
        env = NewsvendorEnv(n_agents=N, batch_size=[R, lanes_for("td")], seed=0)
        return TwoHorizonCollector(env, policy, gamma=0.9, estimator="td", generator=_gen(3))

    full, fast = build(True), build(False)
    for _ in range(3):
        a, b = full.collect(), fast.collect()
        assert set(a.keys(True, True)) == set(b.keys(True, True))
        for k in a.keys(True, True):
            assert torch.equal(a[k], b[k]), k
    assert torch.equal(full.policy.generator.get_state(), fast.policy.generator.get_state())


def test_trainer_steps_are_bit_identical_with_sample_only_acting():
    from netpg_torchrl.trainers import make_newsvendor_netpg

    def build():
        return make_newsvendor_netpg(n_replications=4, n_agents=3, seed=5)

    full, fast = build(), build()
    fast.policy.return_log_prob = False  # a public attribute: nothing patched
    for _ in range(3):
        ma, mb = full.step(), fast.step()
        for k in ma.keys(True, True):
            assert torch.equal(ma[k], mb[k]), k
    for k, v in full.copies.items(True, True):
        assert torch.equal(v, fast.copies[k]), k
    # the negative control: another action seed changes the run
    other = make_newsvendor_netpg(n_replications=4, n_agents=3, seed=6)
    other.policy.return_log_prob = False
    for _ in range(3):
        mc = other.step()
    assert not torch.equal(ma["reward"], mc["reward"])
