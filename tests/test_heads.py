"""Coupled softmax heads (eq. ``eq_policy``) and the policy module around them."""

from __future__ import annotations

import itertools
import math
import re
from statistics import NormalDist

import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torch.func import functional_call
from torchrl.envs.utils import ExplorationType, set_exploration_type

from netpg_torchrl.modules import (
    CoupledCategoricalHead,
    CoupledPolicy,
    InventoryLinearFeatures,
    MLPFeatures,
    make_belief_copies,
    paper_parameters,
    sample_categorical,
    stack_module_params,
)

R, L, N, K, D = 3, 2, 4, 5, 3
INV_KEY = ("agents", "inventory")


def _gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _paper_copies(seed: int = 0, rep=(R,)) -> TensorDict:
    # std 1 (not the paper's 0.3) so that logits and their differences are O(1).
    p = paper_parameters(
        int(torch.Size(rep).numel()), N, n_actions=K, std=1.0, generator=_gen(seed)
    )
    p = p.apply(lambda x: x.double()).reshape(*rep, N)
    return make_belief_copies(p, init="independent", scale=1.0, generator=_gen(seed + 100))


def _inventory(seed: int = 1, shape=(R, L)) -> torch.Tensor:
    return 2.0 * torch.rand(*shape, N, 1, generator=_gen(seed), dtype=torch.float64)


def _paper_head(coupled: bool = True, seed: int = 0, rep=(R,)) -> CoupledCategoricalHead:
    return CoupledCategoricalHead(
        _paper_copies(seed, rep), features=InventoryLinearFeatures(), coupled=coupled
    )


# ----------------------------------------------------------------- references
def _slow_mellowmax_others(x: list[torch.Tensor], n: int) -> torch.Tensor:
    """``log(1/(N-1) sum_{j != n} exp(x_j))`` written out, ``x_j`` of shape ``[K]``."""
    others = [torch.exp(x[j]) for j in range(len(x)) if j != n]
    return torch.log(sum(others) / (len(x) - 1))


def _slow_paper_view(theta: torch.Tensor, s: torch.Tensor, coupled: bool) -> torch.Tensor:
    """Eq. ``eq_policy`` for one holder: ``theta [N, K, 2]`` (its copies of every agent),
    ``s [N]`` inventories -> logits ``z_n [N, K]`` of every agent under this view."""
    x = [theta[j, :, 0] + theta[j, :, 1] * s[j] for j in range(N)]
    if not coupled:
        return torch.stack(x)
    return torch.stack([x[n] - _slow_mellowmax_others(x, n) for n in range(N)])


def _slow_acting_logits(copies: TensorDict, inv: torch.Tensor, coupled: bool) -> torch.Tensor:
    """Agent ``i`` acts with ITS OWN copies ``hat theta^i_j`` (row ``i``): ``[R, L, N, K]``."""
    theta = copies["theta"]
    out = torch.empty(R, L, N, K, dtype=theta.dtype)
    for r, lane, i in itertools.product(range(R), range(L), range(N)):
        out[r, lane, i] = _slow_paper_view(theta[r, i], inv[r, lane, :, 0], coupled)[i]
    return out


def _slow_holder_logits(copies: TensorDict, inv: torch.Tensor, coupled: bool) -> torch.Tensor:
    theta = copies["theta"]
    out = torch.empty(R, L, N, N, K, dtype=theta.dtype)
    for r, lane, h in itertools.product(range(R), range(L), range(N)):
        out[r, lane, h] = _slow_paper_view(theta[r, h], inv[r, lane, :, 0], coupled)
    return out


# --------------------------------------------------------- logits vs references
@pytest.mark.parametrize("coupled", [True, False])
def test_paper_acting_logits_match_eq_policy_loop(coupled):
    head = _paper_head(coupled)
    inv = _inventory()
    got = head.acting_logits(inv)
    assert got.shape == (R, L, N, K)
    torch.testing.assert_close(got, _slow_acting_logits(head.copies.data, inv, coupled))


@pytest.mark.parametrize("coupled", [True, False])
def test_paper_holder_logits_match_loop_and_diagonal_is_acting(coupled):
    head = _paper_head(coupled)
    inv = _inventory()
    z = head.holder_logits(inv)
    assert z.shape == (R, L, N, N, K)
    torch.testing.assert_close(z, _slow_holder_logits(head.copies.data, inv, coupled))
    diag = torch.diagonal(z, dim1=-3, dim2=-2).movedim(-1, -2)
    torch.testing.assert_close(diag, head.acting_logits(inv))


def test_paper_head_several_replication_dims_no_lanes():
    head = _paper_head(rep=(2, 3))
    inv = _inventory(shape=(2, 3))
    flat = CoupledCategoricalHead(
        head.copies.data.reshape(6, N, N), features=InventoryLinearFeatures()
    )
    torch.testing.assert_close(
        head.acting_logits(inv), flat.acting_logits(inv.reshape(6, N, 1)).reshape(2, 3, N, K)
    )


def _mlp(seed: int) -> nn.Module:
    torch.manual_seed(seed)  # only the template's init; MLPFeatures never uses its weights
    return nn.Sequential(nn.Linear(D, 6), nn.Tanh(), nn.Linear(6, K)).double()


def _mlp_copies(seed: int = 0) -> TensorDict:
    nets = [_mlp(j) for j in range(N)]
    stacked = stack_module_params(nets)  # [N]
    g = _gen(seed)
    per_rep = (
        stacked.unsqueeze(0)
        .expand(R, N)
        .apply(lambda p: torch.randn(p.shape, generator=g, dtype=p.dtype))
    )
    return make_belief_copies(per_rep, init="noisy", scale=0.5, generator=_gen(seed + 1))


def _slow_mlp_features(copies: TensorDict, obs: torch.Tensor, lanes) -> torch.Tensor:
    net = _mlp(0)
    out = torch.empty(R, *lanes, N, N, K, dtype=torch.float64)
    for r, i, j in itertools.product(range(R), range(N), range(N)):
        params = {".".join(k): v[r, i, j] for k, v in copies.items(True, True)}
        for lane in itertools.product(*map(range, lanes)):
            out[(r, *lane, i, j)] = functional_call(net, params, (obs[(r, *lane, j)],))
    return out


@pytest.mark.parametrize("lanes", [(), (2,), (2, 3)])
def test_mlp_features_match_per_agent_module_loop(lanes):
    copies = _mlp_copies()
    obs = torch.randn(R, *lanes, N, D, generator=_gen(2), dtype=torch.float64)
    feats = MLPFeatures(_mlp(0))
    expected = _slow_mlp_features(copies, obs, lanes)
    torch.testing.assert_close(feats(copies, obs, 1), expected)
    # each agent's own parameters ([R, N] batch) give the diagonal holder == owner
    own = copies.apply(
        lambda p: torch.diagonal(p, dim1=1, dim2=2).movedim(-1, 1), batch_size=[R, N]
    )
    torch.testing.assert_close(
        feats(own, obs, 1), torch.diagonal(expected, dim1=-3, dim2=-2).movedim(-1, -2)
    )


def test_mlp_head_acting_logits_match_loop():
    copies = _mlp_copies(3)
    obs = torch.randn(R, L, N, D, generator=_gen(4), dtype=torch.float64)
    x = _slow_mlp_features(copies, obs, (L,))  # [R, L, N_h, N_o, K]
    expected = torch.empty(R, L, N, K, dtype=torch.float64)
    for r, lane, i in itertools.product(range(R), range(L), range(N)):
        view = list(x[r, lane, i])
        expected[r, lane, i] = view[i] - _slow_mellowmax_others(view, i)
    head = CoupledCategoricalHead(copies, features=MLPFeatures(_mlp(0)))
    torch.testing.assert_close(head.acting_logits(obs), expected)
    indep = CoupledCategoricalHead(copies, features=MLPFeatures(_mlp(0)), coupled=False)
    torch.testing.assert_close(
        indep.acting_logits(obs), torch.diagonal(x, dim1=-3, dim2=-2).movedim(-1, -2)
    )


# ------------------------------------------------------------------ behaviour
def _changed(head: CoupledCategoricalHead, inv, r: int, i: int, j: int) -> torch.Tensor:
    """Which ``[R, N]`` (replication, acting agent) logits move when copy ``[r, i, j]`` moves."""
    before = head.acting_logits(inv).detach()
    with torch.no_grad():
        head.copies["theta"][r, i, j] += 0.7
    after = head.acting_logits(inv).detach()
    return (after != before).any(-1).any(1)  # over K and lanes


@pytest.mark.parametrize("coupled", [True, False])
def test_acting_agent_reacts_only_to_its_own_copies(coupled):
    inv = _inventory()
    for r, i, j in [(1, 0, 2), (2, 3, 1), (0, 2, 2)]:
        head = _paper_head(coupled)
        moved = _changed(head, inv, r, i, j)
        expected = torch.zeros(R, N, dtype=torch.bool)
        if coupled or i == j:
            # holder i's copy of j (its belief, or its own theta) is in agent i's
            # logits only; the owner j does not see what i believes.
            expected[r, i] = True
        assert torch.equal(moved, expected), (r, i, j)


def test_coupled_agent_ignores_owners_true_parameters():
    # Agent 0 uses its belief hat theta^0_1, not theta_1 = copies[1, 1].
    head = _paper_head(True)
    inv = _inventory()
    moved = _changed(head, inv, 0, 1, 1)
    assert moved[0].tolist() == [False, True, False, False]


# ------------------------------------------------------------------ gradients
def _action(seed: int = 5, shape=(R, L, N)) -> torch.Tensor:
    return torch.randint(0, K, shape, generator=_gen(seed))


def _slow_holder_terms(copies: TensorDict, inv, action, coupled: bool):
    """Per holder ``h``: ``sum_n log pi_n(a_n)`` under view ``h`` and its gradient wrt
    ``theta_h`` alone (beliefs about the others are constants)."""
    theta = copies["theta"].detach()
    value = torch.empty(R, L, N, dtype=theta.dtype)
    grad = torch.zeros_like(theta)
    for r, h in itertools.product(range(R), range(N)):
        own = theta[r, h, h].clone().requires_grad_()
        view = torch.stack([own if j == h else theta[r, h, j] for j in range(N)])
        total = 0.0
        for lane in range(L):
            z = _slow_paper_view(view, inv[r, lane, :, 0], coupled)
            logp = torch.log_softmax(z, -1)[torch.arange(N), action[r, lane]]
            value[r, lane, h] = logp.sum() if coupled else logp[h]
            total = total + logp.sum()
        (grad[r, h, h],) = torch.autograd.grad(total, own)
    return value, grad


@pytest.mark.parametrize("coupled", [True, False])
def test_holder_log_prob_sum_values_and_gradients_match_loop(coupled):
    head = _paper_head(coupled)
    inv, action = _inventory(), _action()
    out = head.holder_log_prob_sum(inv, action)
    assert out.shape == (R, L, N)
    value, grad = _slow_holder_terms(head.copies.data, inv, action, coupled)
    torch.testing.assert_close(out.detach(), value)
    out.sum().backward()
    g = head.copies["theta"].grad
    off = ~torch.eye(N, dtype=torch.bool)
    assert (g[:, off] == 0).all(), "a belief about another agent received a gradient"
    assert (g[:, ~off].abs().sum((-2, -1)) > 0).all(), "some holder got no gradient"
    torch.testing.assert_close(g, grad)


def test_independent_only_own_term_but_same_gradient_as_full_sum():
    inv, action = _inventory(), _action()
    head = _paper_head(False)
    head.holder_log_prob_sum(inv, action).sum().backward()
    short = head.copies["theta"].grad.clone()
    head.zero_grad()
    # the full sum over n of log pi_n under view h (as the coupled path computes it)
    z = head.holder_logits(inv)  # [R, L, N_h, N_n, K]
    a = action.unsqueeze(-2).expand(R, L, N, N)
    full = torch.log_softmax(z, -1).gather(-1, a.unsqueeze(-1)).sum()
    full.backward()
    torch.testing.assert_close(short, head.copies["theta"].grad)


def test_mlp_holder_gradient_only_on_diagonal():
    copies = _mlp_copies(6)
    obs = torch.randn(R, L, N, D, generator=_gen(7), dtype=torch.float64)
    head = CoupledCategoricalHead(copies, features=MLPFeatures(_mlp(0)))
    head.holder_log_prob_sum(obs, _action(8)).sum().backward()
    off = ~torch.eye(N, dtype=torch.bool)
    for _, p in head.copies.items(True, True):
        assert (p.grad[:, off] == 0).all()
        assert (p.grad[:, ~off] != 0).any()


# ---------------------------------------------------------------------- policy
def _policy(seed=0, coupled=True, **kw) -> CoupledPolicy:
    return CoupledPolicy(_paper_head(coupled), observation_key=INV_KEY, generator=_gen(seed), **kw)


def _obs_td(inv=None) -> TensorDict:
    inv = _inventory() if inv is None else inv
    return TensorDict({INV_KEY: inv}, batch_size=[R, L])


def test_policy_writes_documented_keys():
    policy = _policy()
    td = policy(_obs_td())
    action = td["agents", "action"]
    assert action.shape == (R, L, N) and action.dtype == torch.int64
    assert ((action >= 0) & (action < K)).all()
    logits = td["agents", "logits"]
    torch.testing.assert_close(logits, policy.head.acting_logits(_inventory()))
    logp = td["agents", "action_log_prob"]
    assert logp.shape == (R, L, N)
    torch.testing.assert_close(
        logp, torch.log_softmax(logits, -1).gather(-1, action.unsqueeze(-1)).squeeze(-1)
    )
    assert ("agents", "loc") not in td.keys(True)
    assert policy.in_keys == [INV_KEY]
    # out_keys lists exactly what forward wrote (nothing more, nothing less)
    assert policy.out_keys == [
        ("agents", "action"),
        ("agents", "action_log_prob"),
        ("agents", "logits"),
    ]
    written = set(td.keys(True, True)) - {INV_KEY}
    assert written == set(policy.out_keys)


def test_act_is_a_method_of_the_head():
    # a normal method, not attached after the class body
    assert "act" in vars(CoupledCategoricalHead)
    head = _paper_head()
    inv = _inventory()
    out = head.act(inv, _gen(4))  # deterministic defaults to False
    assert set(out) == {"action", "log_prob", *head.extra_outputs}
    again = head.act(inv, _gen(4), False)
    assert torch.equal(out["action"], again["action"])
    mode = head.act(inv, None, deterministic=True)
    assert torch.equal(mode["action"], head.acting_logits(inv).argmax(-1))


def test_head_uses_the_functional_coupling_bit_for_bit():
    from netpg_torchrl.functional.policy import coupled_logits, own_coupled_logits

    head = _paper_head()
    inv = _inventory()
    x = head.features(head.copies, inv, 1)  # [R, L, N_h, N_o, K]
    assert torch.equal(head.acting_logits(inv), own_coupled_logits(x))
    assert torch.equal(head.holder_logits(inv), coupled_logits(x, dim=-2))


def test_policy_replication_dims_come_from_the_copies():
    policy = _policy()
    assert policy.replication_shape == (R,) and policy.replication_dims == 1
    two = CoupledPolicy(_paper_head(rep=(2, 3)), observation_key=INV_KEY)
    assert two.replication_shape == (2, 3) and two.replication_dims == 2


def test_undeclared_head_output_is_an_error():
    class Chatty(CoupledCategoricalHead):
        def act(self, obs, generator, deterministic=False):
            return {**super().act(obs, generator, deterministic), "entropy": obs[..., 0]}

    head = Chatty(_paper_copies(), features=InventoryLinearFeatures())
    policy = CoupledPolicy(head, observation_key=INV_KEY, generator=_gen(0))
    with pytest.raises(KeyError, match="returned 'entropy'.*extra_outputs"):
        policy(_obs_td())


def test_policy_custom_action_key_puts_log_prob_beside_it():
    policy = _policy(action_key=("agents", "act"))
    td = policy(_obs_td())
    assert td["agents", "act"].shape == (R, L, N)
    assert td["agents", "action_log_prob"].shape == (R, L, N)
    assert policy.log_prob_key == ("agents", "action_log_prob")


@pytest.mark.parametrize("kind", [ExplorationType.DETERMINISTIC, ExplorationType.MODE])
def test_policy_deterministic_is_argmax(kind):
    policy = _policy()
    with set_exploration_type(kind):
        td = policy(_obs_td())
    assert torch.equal(td["agents", "action"], td["agents", "logits"].argmax(-1))


def test_policy_sampling_reproducible_and_uses_no_global_rng():
    big = torch.Size([64, L])
    copies = _paper_copies(rep=(64,))
    inv = 2 * torch.rand(*big, N, 1, generator=_gen(1), dtype=torch.float64)

    def act(seed):
        head = CoupledCategoricalHead(copies.clone(), features=InventoryLinearFeatures())
        pol = CoupledPolicy(head, observation_key=INV_KEY, generator=_gen(seed))
        return pol(TensorDict({INV_KEY: inv}, batch_size=big))["agents", "action"]

    torch.manual_seed(0)
    state = torch.get_rng_state()
    a = act(3)
    assert torch.equal(torch.get_rng_state(), state), "the policy consumed the global RNG"
    assert torch.equal(a, act(3))
    assert not torch.equal(a, act(4))
    assert not (a == a[..., :1]).all(), "samples should differ across agents"


def test_sample_categorical_frequencies_match_softmax():
    logits = torch.tensor(
        [[0.5, -1.0, 1.2, 0.0], [3.0, -2.0, 0.0, 0.0], [0.0, -math.inf, 0.0, 1.0]]
    )
    m = 20_000
    draws = sample_categorical(logits.unsqueeze(0).expand(m, 3, 4), _gen(11))
    assert draws.shape == (m, 3) and draws.dtype == torch.int64
    freq = torch.nn.functional.one_hot(draws, 4).double().mean(0)  # [3, 4]
    p = torch.softmax(logits.double(), -1)
    # per-cell binomial z-test, Bonferroni over the 12 cells, family-wise alpha = 1e-3
    z = NormalDist().inv_cdf(1 - 1e-3 / (2 * p.numel()))
    se = (p * (1 - p) / m).sqrt()
    assert ((freq - p).abs() <= z * se + 1e-12).all(), (freq, p)
    assert (draws[:, 2] != 1).all(), "a zero-probability action was drawn"


def test_sample_categorical_one_uniform_per_row():
    logits = torch.randn(5, 7, 3, generator=_gen(12))
    a = sample_categorical(logits, _gen(13))
    g = _gen(13)
    u = torch.rand(5, 7, generator=g)
    cdf = torch.softmax(logits, -1).cumsum(-1)
    expected = (cdf < u.unsqueeze(-1)).sum(-1).clamp_max(2)  # inverse CDF
    assert torch.equal(a, expected)


# ---------------------------------------------------------------------- errors
def test_policy_missing_observation_key():
    policy = _policy()
    td = TensorDict({("agents", "observation"): torch.zeros(R, L, N, 3)}, batch_size=[R, L])
    # str(KeyError) is the repr of its message, so the quotes come back escaped.
    with pytest.raises(KeyError, match=r"needs the key \(.*agents.*inventory.*\) in its input"):
        policy(td)


@pytest.mark.parametrize(
    "shape", [(R + 1, L, N, 1), (R, L, N - 1, 1), (R, L, 1, 1), (R, 1)], ids=str
)
@pytest.mark.parametrize("key", [INV_KEY, "my_obs"])
def test_policy_observation_shape_errors_name_the_key(shape, key):
    policy = CoupledPolicy(_paper_head(), observation_key=key, generator=_gen())
    td = TensorDict({key: torch.zeros(shape, dtype=torch.float64)}, batch_size=shape[:1])
    with pytest.raises(ValueError, match=re.escape(f"observation {key!r} has shape {shape}")):
        policy(td)


def test_head_needs_square_copies():
    bad = TensorDict({"theta": torch.zeros(R, N, N + 1, K, 2)}, [R, N, N + 1])
    with pytest.raises(ValueError, match=r"batch dims \[\*replications, n_agents, n_agents\]"):
        CoupledCategoricalHead(bad, features=InventoryLinearFeatures())


@pytest.mark.parametrize("shape", [(R + 1, N, 1), (R, L, 1, 1), (R,)], ids=str)
def test_features_reject_wrong_observation_shapes(shape):
    # (R, L, 1, 1) used to broadcast silently: every agent saw agent 0's inventory.
    head = _paper_head()
    with pytest.raises(
        ValueError, match=re.escape(f"expected [*replications=(3,), *lanes, n_agents={N}")
    ):
        head.acting_logits(torch.zeros(shape, dtype=torch.float64))
    mlp = CoupledCategoricalHead(_mlp_copies(), features=MLPFeatures(_mlp(0)))
    with pytest.raises(ValueError, match=re.escape("observation ('agents', 'observation')")):
        mlp.acting_logits(torch.zeros(*shape[:-1], D, dtype=torch.float64))


def test_policy_holder_log_prob_sum_reads_its_keys():
    policy = _policy()
    td = policy(_obs_td())
    torch.testing.assert_close(
        policy.holder_log_prob_sum(td),
        policy.head.holder_log_prob_sum(_inventory(), td["agents", "action"]),
    )
    with pytest.raises(KeyError, match="needs the key"):
        policy.holder_log_prob_sum(td.exclude(INV_KEY))
