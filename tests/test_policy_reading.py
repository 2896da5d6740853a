"""Reading a trained NetPG back: ``CoupledPolicy.action_distribution`` (played and true views), and
the estimator choice naming the user's env."""

from __future__ import annotations

import re
import warnings

import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.envs import PettingZooWrapper, SerialEnv

from netpg_torchrl.envs import FiniteMarkovPotentialGame, NewsvendorParallelEnv
from netpg_torchrl.envs.batching import make_batched_env
from netpg_torchrl.modules import (
    CoupledCategoricalHead,
    CoupledGaussianHead,
    CoupledPolicy,
    InventoryLinearFeatures,
    MLPFeatures,
    make_belief_copies,
    paper_parameters,
    stack_module_params,
    true_parameters,
)
from netpg_torchrl.modules.coupled_gaussian import unsquash
from netpg_torchrl.modules.from_specs import EncodedActionHead
from netpg_torchrl.trainers.dropin import choose_estimator, make_dropin_netpg

R, N, K, D_OBS, A = 2, 3, 3, 4, 2
INV_KEY = ("agents", "inventory")
N_SAMPLES = 4000  # lanes of one fixed observation: the empirical law of one draw per lane


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _chi2_sf(stat: torch.Tensor, dof: int) -> float:
    """``P(chi2_dof > stat)``: the regularised upper incomplete gamma function."""
    return float(torch.special.gammaincc(torch.tensor(dof / 2, dtype=torch.float64), stat / 2))


def _categorical_policy(coupled: bool = True, seed: int = 0) -> CoupledPolicy:
    # std 1 and independent beliefs of scale 1: the played and true views differ by O(1).
    p = paper_parameters(R, N, n_actions=K, std=1.0, generator=_gen(seed)).apply(
        lambda x: x.double()
    )
    copies = make_belief_copies(p, init="independent", scale=1.0, generator=_gen(seed + 1))
    head = CoupledCategoricalHead(copies, features=InventoryLinearFeatures(), coupled=coupled)
    return CoupledPolicy(head, observation_key=INV_KEY, generator=_gen(seed + 2))


def _inventory(shape=(R,), seed: int = 3) -> torch.Tensor:
    return 2.0 * torch.rand(*shape, N, 1, generator=_gen(seed), dtype=torch.float64)


def _net() -> nn.Module:
    return nn.Sequential(nn.Linear(D_OBS, 5), nn.Tanh(), nn.Linear(5, A)).double()


def _gaussian_policy(bounded: bool, coupled: bool = True, seed: int = 0) -> CoupledPolicy:
    torch.manual_seed(seed)  # test-only: nn.Linear init; the package never seeds globally
    nets = stack_module_params([_net() for _ in range(R * N)]).reshape(R, N)
    net = make_belief_copies(nets, init="independent", scale=0.7, generator=_gen(seed + 1))
    log_std = 0.3 * torch.randn(R, N, N, A, generator=_gen(seed + 2), dtype=torch.float64) - 0.5
    copies = TensorDict({"net": net, "log_std": log_std}, batch_size=[R, N, N])
    kw = {"low": torch.tensor([-1.0, -2.0]).double(), "high": torch.tensor([1.0, 0.5]).double()}
    head = CoupledGaussianHead(
        copies, features=MLPFeatures(_net()), coupled=coupled, **(kw if bounded else {})
    )
    return CoupledPolicy(head, observation_key=("agents", "observation"), generator=_gen(seed + 3))


def _observation(shape=(R,), seed: int = 4) -> torch.Tensor:
    return torch.randn(*shape, N, D_OBS, generator=_gen(seed), dtype=torch.float64)


def _sample_actions(policy: CoupledPolicy, obs: torch.Tensor) -> torch.Tensor:
    """``N_SAMPLES`` actions at the one observation ``obs [R, N, d]``: ``[R, N_SAMPLES, N, ...]``."""
    lanes = obs.unsqueeze(1).expand(R, N_SAMPLES, *obs.shape[1:])
    td = TensorDict({policy.observation_key: lanes}, batch_size=[R, N_SAMPLES])
    with torch.no_grad():
        return policy(td).get(policy.action_key)


# ------------------------------------------------------------ categorical heads
def test_sampled_action_frequencies_match_played_probs_and_reject_true_view():
    policy = _categorical_policy()
    inv = _inventory()
    with torch.no_grad():
        played = policy.action_distribution(inv, view="played")
        true = policy.action_distribution(inv, view="true")
    assert played.batch_size == (R, N) and played["probs"].shape == (R, N, K)
    counts = torch.nn.functional.one_hot(_sample_actions(policy, inv), K).sum(1).double()
    dof = R * N * (K - 1)

    def p_value(probs: torch.Tensor) -> float:
        expected = N_SAMPLES * probs
        return _chi2_sf(((counts - expected) ** 2 / expected).sum(), dof)

    assert p_value(played["probs"]) > 1e-3
    # Negative control: with inexact beliefs the true-parameter policy is not what is played.
    assert (played["probs"] - true["probs"]).abs().max() > 0.05
    assert p_value(true["probs"]) < 1e-8


@pytest.mark.parametrize("coupled", [True, False])
def test_true_view_equals_a_head_rebuilt_with_exact_beliefs(coupled):
    policy = _categorical_policy(coupled)
    inv = _inventory(shape=(R, 5))
    exact = make_belief_copies(true_parameters(policy.copies.detach()), init="exact")
    rebuilt = CoupledCategoricalHead(exact, features=InventoryLinearFeatures(), coupled=coupled)
    with torch.no_grad():
        true = policy.action_distribution(inv, view="true")
        played = policy.action_distribution(inv, view="played")
        ref = torch.softmax(rebuilt.acting_logits(inv), -1)
        acting = torch.softmax(policy.head.acting_logits(inv), -1)
    torch.testing.assert_close(true["probs"], ref, rtol=0, atol=1e-12)
    torch.testing.assert_close(played["probs"], acting, rtol=0, atol=0)
    # independent policies ignore beliefs: both views are the same policy
    assert torch.equal(played["probs"], true["probs"]) == (not coupled)


def test_reading_draws_no_random_numbers():
    policy = _categorical_policy()
    gen_state, global_state = policy.generator.get_state(), torch.random.get_rng_state()
    for view in ("played", "true"):
        policy.action_distribution(_inventory(), view=view)
    assert torch.equal(policy.generator.get_state(), gen_state)
    assert torch.equal(torch.random.get_rng_state(), global_state)
    # Negative control: acting does advance the policy's stream.
    _sample_actions(policy, _inventory())
    assert not torch.equal(policy.generator.get_state(), gen_state)


def test_observation_forms_agree():
    policy = _categorical_policy()
    batch = _inventory(shape=(R, 4, 2))  # a [*R, *B, N, d] batch of observations
    out = policy.action_distribution(batch)
    assert out.batch_size == (R, 4, 2, N)
    one = policy.action_distribution(batch[:, 1, 0])
    torch.testing.assert_close(out["probs"][:, 1, 0], one["probs"], rtol=0, atol=1e-12)
    td = TensorDict({INV_KEY: batch}, batch_size=[R, 4, 2])
    assert torch.equal(policy.action_distribution(td, "true")["probs"],
                       policy.action_distribution(batch, "true")["probs"])  # fmt: skip
    shared = _inventory(shape=())  # one [N, d] observation for every run
    torch.testing.assert_close(
        policy.action_distribution(shared)["probs"],
        policy.action_distribution(shared.expand(R, N, 1))["probs"],
        rtol=0,
        atol=0,
    )
    torch.testing.assert_close(out["probs"].sum(-1), torch.ones(R, 4, 2, N, dtype=torch.float64))


def test_one_hot_encoded_head_reads_the_same_distribution():
    policy = _categorical_policy()
    encoded = CoupledPolicy(
        EncodedActionHead(policy.head, kind="one_hot", n_actions=K, dtype=torch.int64),
        observation_key=INV_KEY,
        generator=_gen(2),
    )
    inv = _inventory()
    for view in ("played", "true"):
        assert torch.equal(encoded.action_distribution(inv, view)["probs"],
                           policy.action_distribution(inv, view)["probs"])  # fmt: skip
    # index k of probs is the one-hot vector e_k: same draws, same actions
    onehot = _sample_actions(encoded, inv)
    assert torch.equal(onehot.argmax(-1), _sample_actions(_categorical_policy(), inv))


def test_torch_distribution_log_prob_is_the_policy_log_prob():
    policy = _categorical_policy()
    inv = _inventory(shape=(R, 7))
    td = policy(TensorDict({INV_KEY: inv}, batch_size=[R, 7]))
    dist = policy.torch_distribution(inv)
    assert dist.batch_shape == (R, 7, N)
    torch.testing.assert_close(
        dist.log_prob(td["agents", "action"]), td["agents", "action_log_prob"], rtol=0, atol=1e-12
    )


def test_bad_view_and_observation_are_named():
    policy = _categorical_policy()
    with pytest.raises(ValueError, match="view='truth' is not a policy view"):
        policy.action_distribution(_inventory(), view="truth")
    with pytest.raises(ValueError, match=r"observation 'observation' has shape \(3, 3, 1\)"):
        policy.action_distribution(torch.zeros(3, N, 1))  # 3 runs, the copies hold 2
    with pytest.raises(KeyError, match="inventory"):
        policy.action_distribution(TensorDict({"x": torch.zeros(R, 1)}, batch_size=[R]))
    with pytest.raises(TypeError, match="observation must be a tensor"):
        policy.action_distribution(inv := _inventory().numpy())  # noqa: F841


# ------------------------------------------------------------- Gaussian heads
def _moment_p_values(
    u: torch.Tensor, loc: torch.Tensor, scale: torch.Tensor
) -> tuple[float, float]:
    """Chi-square p-values of the sample means and variances of ``u [R, S, N, A]`` against ``loc, scale``."""
    n = u.shape[1]
    z_mean = (u.mean(1) - loc) / (scale / n**0.5)
    # (n - 1) s^2 / sigma^2 ~ chi2(n - 1): standardised, approximately N(0, 1) at n = 4000
    z_var = ((n - 1) * u.var(1) / scale**2 - (n - 1)) / (2 * (n - 1)) ** 0.5
    dof = loc.numel()
    return _chi2_sf((z_mean**2).sum(), dof), _chi2_sf((z_var**2).sum(), dof)


@pytest.mark.parametrize("bounded", [False, True])
def test_sampled_gaussian_actions_match_played_loc_scale_and_reject_true_view(bounded):
    policy = _gaussian_policy(bounded)
    obs = _observation()
    with torch.no_grad():
        played = policy.action_distribution(obs)
        true = policy.action_distribution(obs, view="true")
    assert played.batch_size == (R, N) and played["loc"].shape == played["scale"].shape == (R, N, A)
    action = _sample_actions(policy, obs)
    head = policy.head
    u = unsquash(action, head.low, head.high) if bounded else action
    p_mean, p_var = _moment_p_values(u, played["loc"], played["scale"])
    assert p_mean > 1e-3 and p_var > 1e-3
    # Negative control: the beliefs move the mean (eq_policy's mellowmax), not the std.
    torch.testing.assert_close(true["scale"], played["scale"], rtol=0, atol=0)
    assert _moment_p_values(u, true["loc"], true["scale"])[0] < 1e-8


@pytest.mark.parametrize("bounded", [False, True])
def test_gaussian_true_view_equals_exact_rebuild_and_torch_log_prob(bounded):
    policy = _gaussian_policy(bounded)
    obs = _observation(shape=(R, 6))
    head = policy.head
    exact = make_belief_copies(true_parameters(policy.copies.detach()), init="exact")
    kw = {"low": head.low, "high": head.high} if bounded else {}
    rebuilt = CoupledGaussianHead(exact, features=MLPFeatures(_net()), **kw)
    with torch.no_grad():
        true = policy.action_distribution(obs, view="true")
        loc, log_std = rebuilt.acting_params(obs)
        td = policy(TensorDict({policy.observation_key: obs}, batch_size=[R, 6]))
        dist = policy.torch_distribution(obs)
    torch.testing.assert_close(true["loc"], loc, rtol=0, atol=1e-12)
    torch.testing.assert_close(true["scale"], log_std.exp(), rtol=0, atol=1e-12)
    assert dist.batch_shape == (R, 6, N) and dist.event_shape == (A,)
    torch.testing.assert_close(
        dist.log_prob(td["agents", "action"]), td["agents", "action_log_prob"], rtol=1e-6, atol=1e-6
    )


# ------------------------------------- the estimator choice names the user's env
def _newsvendor_fn(*, n_envs: int, seed: int):
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="PettingZoo in TorchRL is tested")
        return PettingZooWrapper(NewsvendorParallelEnv(n_agents=3), seed=seed)


def _flat_finite_fn(*, n_envs: int, seed: int):  # a flat [B] batch: reshaped by a TransformedEnv
    return FiniteMarkovPotentialGame(n_agents=2, batch_size=(n_envs,), seed=seed)


def _unbatched_finite_fn(*, n_envs: int, seed: int):  # batch []: stacked in a SerialEnv
    return FiniteMarkovPotentialGame(n_agents=2, seed=seed)


def test_estimator_choice_names_the_env_that_env_fn_returns(capsys):
    env = make_batched_env(_newsvendor_fn, (2, 1), seed=0)
    assert isinstance(env.base_env, SerialEnv)  # what the old message named
    chosen, reason = choose_estimator(env)
    user = "PettingZooWrapper (from env_fn _newsvendor_fn, stacked in a SerialEnv)"
    assert chosen == "learned_baseline" and reason.startswith(f"{user} cannot be reset")
    with pytest.raises(ValueError, match=re.escape(f"but {user} cannot be reset to one")):
        choose_estimator(env, "advantage")
    env.close(raise_if_closed=False)
    for batched, named in (
        ("serial", user),
        ("auto", "NewsvendorParallelEnv (from env_fn _newsvendor_fn, batched in a PettingZooBatchedEnv)"),
    ):  # fmt: skip
        make_dropin_netpg(
            _newsvendor_fn, n_replications=1, policy_kwargs={"num_cells": (4,)},
            baseline_kwargs={"num_cells": (4,)}, baseline_warmup=0, batched=batched,
        )  # fmt: skip
        assert f"estimator='learned_baseline': {named} cannot be reset" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("env_fn", "layers"),
    [(_flat_finite_fn, "TransformedEnv"), (_unbatched_finite_fn, "TransformedEnv / SerialEnv")],
)
def test_restorable_env_behind_a_batching_layer_is_named_with_the_fix(env_fn, layers):
    env = make_batched_env(env_fn, (2, 1), seed=0)
    chosen, reason = choose_estimator(env)
    assert chosen == "learned_baseline"
    assert reason.startswith(
        f"FiniteMarkovPotentialGame can be reset to a saved state, but the {layers} batching it "
        "does not forward reset-to-state: let env_fn accept batch_size="
    )
    with pytest.raises(
        ValueError, match="but the batched env built from FiniteMarkovPotentialGame"
    ):
        choose_estimator(env, "td")
    env.close(raise_if_closed=False)
    # Negative control: built at the final batch size, the same env is restorable and named.
    direct = FiniteMarkovPotentialGame(n_agents=2, batch_size=(2, 2), seed=0)
    chosen, reason = choose_estimator(direct)
    assert chosen == "advantage" and reason.startswith("FiniteMarkovPotentialGame can be reset")


def test_reading_a_dropin_trainer_back_from_its_env_data():
    def finite_fn(*, batch_size, seed):
        return FiniteMarkovPotentialGame(n_agents=2, batch_size=batch_size, seed=seed)

    trainer = make_dropin_netpg(
        finite_fn, n_replications=2, collector="sync", samples_per_run=2, estimator="q",
        verbose=False,
        policy_kwargs={"num_cells": (4,)},
    )  # fmt: skip
    trainer.train(1)
    policy, env = trainer.policy, trainer.collector.env
    td = env.reset()  # [R, M, L]: observations as the collector sees them
    state = policy.generator.get_state()
    with torch.no_grad():
        played = policy.action_distribution(td)
        true = policy.action_distribution(td, "true")
    assert played.batch_size == (*env.batch_size, 2) and played["probs"].shape[-1] == 2
    assert torch.equal(policy.generator.get_state(), state)
    # the drop-in beliefs start from the prior, not the truth: the two views differ
    assert not torch.allclose(played["probs"], true["probs"])
    torch.testing.assert_close(
        played["logits"], policy.head.acting_logits(td[policy.observation_key]), rtol=0, atol=0
    )
