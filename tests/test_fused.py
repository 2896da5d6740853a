"""The fused engine against the library's TorchRL pieces and slow references."""

from __future__ import annotations

import math

import pytest
import torch
from scipy.stats import norm
from tensordict import TensorDict

from netpg_torchrl.envs.newsvendor_math import NewsvendorParams
from netpg_torchrl.functional.metrics import METRICS
from netpg_torchrl.functional.schedule import step_size
from netpg_torchrl.functional.score import others_index, paper_score_bl
from netpg_torchrl.fused.engine import FusedNewsvendorNetPG, FusedRunSpec
from netpg_torchrl.graphs import ErdosRenyiGraph, equal_neighbor_weights, graph_from_name
from netpg_torchrl.modules import (
    CoupledCategoricalHead,
    InventoryLinearFeatures,
    make_belief_copies,
)
from netpg_torchrl.modules.beliefs import paper_parameters
from netpg_torchrl.trainers.newsvendor import make_newsvendor_netpg
from netpg_torchrl.transforms import belief_error


def _tv_star():
    return graph_from_name("tv_star", 5)


@pytest.mark.parametrize("coupled", [True, False])
def test_paper_score_matches_autograd(coupled):
    g = torch.Generator().manual_seed(0)
    R, N = 6, 5
    copies = make_belief_copies(
        paper_parameters(R, N, std=1.0, generator=g), init="noisy", scale=0.5, generator=g
    )
    head = CoupledCategoricalHead(copies, features=InventoryLinearFeatures(), coupled=coupled)
    inv = torch.rand(R, N, 1, generator=g)
    a = torch.randint(0, N, (R, N), generator=g)
    head.holder_log_prob_sum(inv, a).sum().backward()
    grad = head.copies["theta"].grad
    ref = torch.diagonal(grad, dim1=1, dim2=2).permute(0, 3, 1, 2)  # [R, N, K, 2]
    theta_bl = head.copies["theta"].detach().permute(1, 2, 3, 4, 0)
    out = paper_score_bl(theta_bl, inv[..., 0].T, a.T, coupled).permute(3, 0, 1, 2)
    torch.testing.assert_close(out, ref, atol=1e-5, rtol=1e-5)
    # per-run flags select per run
    flags = torch.tensor([coupled, not coupled] * 3)
    mixed = paper_score_bl(theta_bl, inv[..., 0].T, a.T, flags).permute(3, 0, 1, 2)
    torch.testing.assert_close(mixed[0::2], ref[0::2], atol=1e-5, rtol=1e-5)
    assert not torch.allclose(mixed[1::2], ref[1::2], atol=1e-3)


def _gradients_both_ways(estimator, coupled, R):
    """Per-replication gradient estimates at the same theta from the TorchRL pipeline
    (collector + NetPGLoss + autograd) and from the fused engine (closed form)."""
    tr = make_newsvendor_netpg(
        n_replications=R,
        estimator=estimator,
        policy="coupled" if coupled else "independent",
        belief_init="noisy",
        init_std=2.0,
        gamma=0.6,  # short horizons: cheap, and a strong signal per sample
        seed=1,
    )
    theta0 = tr.copies["theta"].detach().clone()
    tr.loss(tr.collector.collect())["loss_netpg"].backward()
    ref = torch.diagonal(-tr.copies["theta"].grad, dim1=1, dim2=2).permute(0, 3, 1, 2).double()
    e = FusedNewsvendorNetPG(
        [FusedRunSpec("x", coupled=coupled, graph=_tv_star())],
        n_replications=R,
        estimator=estimator,
        gamma=0.6,
        seed=7,
    )
    e.set_parameters(theta0)
    return e.collect_gradients().double(), ref


def _z_threshold(n_coords: int, alpha: float = 1e-3) -> float:
    return float(norm.ppf(1 - alpha / (2 * n_coords)))  # two-sided, Bonferroni over coordinates


@pytest.mark.parametrize(
    ("estimator", "coupled"), [("advantage", True), ("td", True), ("q", False)]
)
def test_fused_gradient_mean_matches_torchrl_pipeline(estimator, coupled):
    """Both are unbiased for the same grad u(theta): their means must agree within noise."""
    R = 3000
    g, ref = _gradients_both_ways(estimator, coupled, R)
    se = (g.var(0) / R + ref.var(0) / R).sqrt()
    z = ((g.mean(0) - ref.mean(0)) / se).abs()
    assert z.max() < _z_threshold(z.numel()), f"max |z| = {z.max():.2f}"


def test_fused_vs_pipeline_check_has_power():
    """Where the gradient is resolved, an estimate off by a factor 2 is rejected."""
    R = 8000
    g, ref = _gradients_both_ways("q", True, R)
    se = (g.var(0) / R + ref.var(0) / R).sqrt()
    zmax = _z_threshold(g[0].numel())
    assert ((g.mean(0) - ref.mean(0)) / se).abs().max() < zmax
    snr = (ref.mean(0) / (ref.std(0) / R**0.5)).abs()
    assert snr.max() > zmax  # the gradient is resolved, so the comparison is not vacuous
    assert ((2.0 * g.mean(0) - ref.mean(0)) / se).abs().max() > zmax


def _engine(**kw):
    specs = kw.pop(
        "specs",
        [
            FusedRunSpec("cpl", coupled=True, alpha0=0.5, beta=0.5, graph=_tv_star()),
            FusedRunSpec("ind", coupled=False, alpha0=0.1, beta=0.75),
        ],
    )
    return FusedNewsvendorNetPG(specs, n_replications=kw.pop("R", 4), **kw)


def test_run_metrics_layout_schedule_and_determinism():
    m1 = _engine(seed=3).run(6)
    m2 = _engine(seed=3).run(6)
    assert m1.batch_size == torch.Size([6, 2, 4])
    assert tuple(m1.keys()) == tuple(METRICS)
    for k in ("reward", "return_estimate", "grad_norm", "belief_error", "alpha"):
        assert torch.equal(m1[k], m2[k]), k
        assert torch.isfinite(m1[k]).all()
    t = torch.arange(1, 7, dtype=torch.float64)
    torch.testing.assert_close(m1["alpha"][:, 0, 0], (0.5 / t**0.5).to(torch.float32).double())
    torch.testing.assert_close(m1["alpha"][:, 1, 0], (0.1 / t**0.75).to(torch.float32).double())
    assert torch.equal(m1["alpha"][:, 1, 0], step_size(0.1, t, 0.75).float().double())
    assert (m1["belief_error"][:, 1] == 0).all()  # independent learners keep no beliefs
    assert (m1["belief_error"][:, 0] > 0).all()
    assert not torch.equal(m1["reward"], _engine(seed=4).run(6)["reward"])


def test_update_applies_step_then_consensus_like_slow_loop():
    e = _engine(R=3, seed=5)
    e.play_episodes()
    idx = torch.arange(e.B)
    before = e.parameters().clone()  # [B, N, N, K, 2]
    grad = e.gradients(idx).permute(3, 0, 1, 2)  # [B, N, K, 2]
    seen = {}
    e._update(idx, lambda it, idx, metrics: seen.update(metrics))
    assert tuple(seen) == tuple(METRICS)
    after = e.parameters()
    # the engine's belief error and gradient norm are the library's / the paper's
    lib = belief_error(TensorDict({"theta": after.clone()}, batch_size=after.shape[:3]))
    torch.testing.assert_close(seen["belief_error"], torch.where(e.coupled, lib, 0.0))
    torch.testing.assert_close(seen["grad_norm"], grad.square().sum((2, 3)).sqrt().mean(1))
    torch.testing.assert_close(seen["return_estimate"], e._estimate(idx))
    torch.testing.assert_close(seen["alpha"], e.alpha0.float())
    N = e.N
    w = equal_neighbor_weights(_tv_star().adjacency(0))
    for b in range(e.B):
        coupled = bool(e.coupled[b])
        alpha = float(e.alpha0[b])  # first iteration: alpha_1 = alpha_0
        stepped = before[b].clone()
        for i in range(N):
            stepped[i, i] += alpha * grad[b, i]
        expect = stepped.clone()
        if coupled:
            for i in range(N):
                for j in range(N):
                    if i != j:
                        expect[i, j] = sum(w[i, m] * stepped[m, j] for m in range(N))
        torch.testing.assert_close(after[b], expect, atol=1e-5, rtol=1e-5)
    assert (e.it == 1).all()


def test_errors_name_the_argument():
    with pytest.raises(ValueError, match="needs a communication graph"):
        FusedNewsvendorNetPG([FusedRunSpec("x", coupled=True)], n_replications=2)
    with pytest.raises(ValueError, match="periodic graph"):
        FusedNewsvendorNetPG(
            [FusedRunSpec("x", graph=ErdosRenyiGraph(5, 0.5, generator=torch.Generator()))],
            n_replications=2,
        )
    with pytest.raises(ValueError, match="alpha0"):
        FusedNewsvendorNetPG([FusedRunSpec("x", alpha0=0.0, graph=_tv_star())], n_replications=2)
    with pytest.raises(ValueError, match="beta"):
        FusedNewsvendorNetPG([FusedRunSpec("x", beta=1.5, graph=_tv_star())], n_replications=2)
    with pytest.raises(ValueError, match="n_replications"):
        FusedNewsvendorNetPG([FusedRunSpec("x", graph=_tv_star())], n_replications=0)
    with pytest.raises(ValueError, match="estimator"):
        FusedNewsvendorNetPG(
            [FusedRunSpec("x", graph=_tv_star())], n_replications=1, estimator="sarsa"
        )
    with pytest.raises(ValueError, match="gamma"):
        FusedNewsvendorNetPG([FusedRunSpec("x", graph=_tv_star())], n_replications=1, gamma=1.0)
    e = _engine(R=1)
    with pytest.raises(ValueError, match="expected"):
        e.set_parameters(torch.zeros(1, 5, 5, 5, 2))
    assert math.isfinite(float(e.run(1)["reward"].sum()))


def test_example_fused_backend_end_to_end(tmp_path):
    """`--backend fused` runs the same experiment layer (config, CSV, plot) with the fast engine."""
    from netpg_torchrl.runs.config import parse_args
    from netpg_torchrl.runs.experiment import run_experiment

    cfg = parse_args(
        [
            "--backend",
            "fused",
            "--replications",
            "3",
            "--iterations",
            "4",
            "--logger",
            "csv",
            "--output-dir",
            str(tmp_path),
            "--no-progress",
        ]
    )
    res = run_experiment(cfg, log=None)
    assert res.metrics.batch_size == torch.Size([4, 3])
    for key in ("reward", "grad_norm", "belief_error", "alpha", "env_steps"):
        assert torch.isfinite(res.metrics[key]).all()
    assert (tmp_path / "metrics.csv").exists() and (tmp_path / "config.yaml").exists()
    resume = parse_args(["--backend", "fused", "--resume", "--output-dir", str(tmp_path)])
    with pytest.raises(ValueError, match="no checkpoint"):
        run_experiment(resume, log=None)


def test_run_can_be_called_again_without_reusing_an_old_episode():
    e = _engine(R=10, seed=9)
    last = e.run(3)[-1]
    first = e.run(1)[0]
    assert (e.it == 4).all()
    # a stale episode would give iteration 4 exactly iteration 3's estimates in every run
    assert not torch.equal(first["reward"], last["reward"])
    assert not torch.equal(first["return_estimate"], last["return_estimate"])


def _reference_actions(theta, inv, u, coupled):
    """Inverse-CDF sampling of eq. eq_policy in float64, straight from the definition."""
    th, inv, u = theta.double(), inv.double(), u.double()
    N = th.shape[0]
    x = th[:, :, :, 0] + th[:, :, :, 1] * inv.unsqueeze(0).unsqueeze(2)  # [N_h, N_o, K, B]
    ar = torch.arange(N)
    own = x[ar, ar]  # [N, K, B]
    if coupled:
        mm = torch.stack(
            [
                torch.logsumexp(x[i, [j for j in range(N) if j != i]], 0) - math.log(N - 1)
                for i in range(N)
            ]
        )
        own = own - mm
    p = torch.softmax(own, 1)
    cdf = p.cumsum(1)
    return (cdf < u.unsqueeze(1)).sum(1).clamp_max(N - 1)


@pytest.mark.parametrize("coupled", [True, False])
@pytest.mark.parametrize("std", [1.0, 30.0])
def test_sampling_tables_and_both_paths_match_the_definition(coupled, std):
    from netpg_torchrl.fused.kernels import (
        FAST_SPAN,
        sample_actions,
        sampling_tables,
    )

    g = torch.Generator().manual_seed(int(std))
    B, N = 400, 5
    theta = std * torch.randn(N, N, N, 2, B, generator=g)
    inv = torch.rand(N, B, generator=g)
    u = torch.rand(N, B, generator=g)
    flags = torch.full((B,), coupled)
    a_own, b_own, a_oth, b_oth, span = sampling_tables(theta, flags, 1.0)
    if not coupled:
        assert (a_oth == 0).all() and (b_oth == 0).all()
    ref = _reference_actions(theta, inv, u, coupled)
    oj = others_index(N)
    stable = sample_actions(inv, u, a_own, b_own, a_oth, b_oth, oj, fast=False)
    assert (stable == ref).float().mean() > 0.998
    if not coupled:  # without coupled runs the engine drops the others' tables
        no_oth = sample_actions(inv, u, a_own, b_own, None, None, oj, fast=False)
        assert (no_oth == ref).float().mean() > 0.998
    if std == 1.0:
        assert float(span.amax()) <= FAST_SPAN  # the one-exp path is valid here ...
        fast = sample_actions(inv, u, a_own, b_own, a_oth, b_oth, oj, fast=True)
        assert (fast == ref).float().mean() > 0.998
    else:
        assert float(span.amax()) > FAST_SPAN  # ... and would not be here


def test_one_engine_mixes_estimators_per_run():
    specs = [
        FusedRunSpec("q", graph=_tv_star(), estimator="q"),
        FusedRunSpec("adv", coupled=False, estimator="advantage"),
        FusedRunSpec("td", graph=_tv_star(), estimator="td"),
    ]
    e = FusedNewsvendorNetPG(specs, n_replications=20, seed=4, slots=7)
    assert e.n_jobs.tolist() == [1] * 20 + [2] * 20 + [3] * 20
    e.play_episodes()
    q, v1, v2 = e.res
    r_hat = e._estimate(torch.arange(e.B))
    torch.testing.assert_close(r_hat[:20], q[:20])
    torch.testing.assert_close(r_hat[20:40], (q - v1)[20:40])
    torch.testing.assert_close(r_hat[40:], (e.rT1 + e.gamma * v2 - v1)[40:])
    assert (v1[:20] == 0).all() and (v2[:40] == 0).all()  # no value rollouts were run there
    # every rollout takes at least one step: main T1 + T2 + 1, value T2 + 1
    assert (e.run_steps >= e.n_jobs).all() and int(e.run_steps.sum()) == e.lane_steps
    assert e.lane_steps <= e.slot_steps  # 7 slots shared by 60 runs' 120 rollouts
    with pytest.raises(ValueError, match="spec 'x'.*estimator"):
        FusedNewsvendorNetPG(
            [FusedRunSpec("x", graph=_tv_star(), estimator="sarsa")], n_replications=1
        )


def _four_agents(**kw):
    return FusedNewsvendorNetPG(
        [FusedRunSpec("c", graph=graph_from_name("tv_star", 4)), FusedRunSpec("i", coupled=False)],
        n_replications=3,
        seed=2,
        **kw,
    )


def test_game_from_params_or_keywords_is_the_same_engine():
    game = NewsvendorParams(n_agents=4, demand=2.0, inventory_cost=0.3, initial_inventory=0.5)
    by_params = _four_agents(params=game)
    assert by_params.params == game and by_params.N == 4 and by_params.s_max == 2.0
    by_keywords = _four_agents(n_agents=4, demand=2.0, inventory_cost=0.3, initial_inventory=0.5)
    both = _four_agents(params=game, n_agents=4, demand=2)  # agreeing keywords are fine
    m = by_params.run(4)
    for other in (by_keywords.run(4), both.run(4)):
        for k in METRICS:
            assert torch.equal(m[k], other[k]), k
    assert torch.equal(by_params.parameters(), by_keywords.parameters())
    # and the game matters: the paper's game gives other rewards
    paper = _four_agents(n_agents=4).run(4)
    assert paper["reward"].sum() != m["reward"].sum()


def test_game_errors_name_the_argument():
    with pytest.raises(ValueError, match=r"demand=3.0 vs params.demand=1.0"):
        _four_agents(params=NewsvendorParams(n_agents=4), demand=3.0)
    with pytest.raises(ValueError, match=r"n_agents=5 vs params.n_agents=4.*not both"):
        _four_agents(params=NewsvendorParams(n_agents=4), n_agents=5)
    with pytest.raises(TypeError, match="params must be a NewsvendorParams"):
        _four_agents(params={"n_agents": 4})
    with pytest.raises(ValueError, match="demand"):
        _four_agents(n_agents=4, demand=-1.0)
    with pytest.raises(ValueError, match="n_agents"):
        FusedNewsvendorNetPG([FusedRunSpec("i", coupled=False)], n_replications=1, n_agents=1)
