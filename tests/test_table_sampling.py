"""TableSampledHead: the paper's coupled head drawing from cached pre-shifted tables.

Checked against the slow obvious definition (the frequencies of its draws against
``softmax(z^i_i)`` of eq. ``eq_policy`` computed by the default head), with negative
controls; the cache against in-place parameter changes; the pipeline's gradient against
the default sampler's (both unbiased for the same gradient).
"""

from __future__ import annotations

import pytest
import torch
from scipy.stats import norm

from netpg_torchrl.functional.sampling import FAST_SPAN
from netpg_torchrl.modules import (
    CoupledCategoricalHead,
    InventoryLinearFeatures,
    TableSampledHead,
    make_belief_copies,
    paper_parameters,
)
from netpg_torchrl.trainers import make_newsvendor_netpg

R, N, LANES, S_MAX = 3, 4, 40000, 2.0


def _heads(coupled: bool, std: float = 1.0, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    copies = make_belief_copies(
        paper_parameters(R, N, std=std, generator=g), init="noisy", scale=1.0, generator=g
    )
    fast = TableSampledHead(copies.clone(), s_max=S_MAX, coupled=coupled)
    ref = CoupledCategoricalHead(
        copies.clone(), features=InventoryLinearFeatures(), coupled=coupled
    )
    inv = torch.rand(R, 1, N, 1, generator=g) * S_MAX
    return fast, ref, inv.expand(R, LANES, N, 1).contiguous()


def _max_z(actions: torch.Tensor, probs: torch.Tensor) -> float:
    """Largest |z| of the action frequencies ``[R, L, N]`` against ``probs [R, N, K]``."""
    k = probs.shape[-1]
    freq = torch.nn.functional.one_hot(actions, k).double().mean(1)  # [R, N, K]
    p = probs.detach().double()
    se = (p * (1 - p) / actions.shape[1]).sqrt().clamp_min(1e-12)
    return float(((freq - p) / se).abs().amax())


Z = float(norm.ppf(1 - 1e-4 / (2 * R * N * N)))  # two-sided, Bonferroni over cells


@pytest.mark.parametrize("coupled", [True, False])
@pytest.mark.parametrize("std", [1.0, 40.0])
def test_draws_follow_the_acting_view(coupled, std):
    """Frequencies match softmax(z^i_i) on both paths: std 40 puts the span over FAST_SPAN."""
    fast, ref, inv = _heads(coupled, std)
    _, is_fast = fast.tables()
    assert is_fast == (std == 1.0)
    if std != 1.0:
        assert float(fast.tables()[0].span.amax()) > FAST_SPAN
    a = fast.sample(inv, torch.Generator().manual_seed(1))
    assert a.shape == (R, LANES, N) and a.dtype == torch.int64
    probs = ref.distribution_params(inv[:, :1])["probs"][:, 0]  # [R, N, K]
    assert _max_z(a, probs) < Z


def test_the_frequency_check_rejects_another_view():
    """Negative control: the same draws against the exact-belief policy (another view of
    eq. eq_policy when beliefs are noisy) are rejected."""
    fast, ref, inv = _heads(True)
    a = fast.sample(inv, torch.Generator().manual_seed(1))
    wrong = ref.distribution_params(inv[:, :1], exact_beliefs=True)["probs"][:, 0]
    assert _max_z(a, wrong) > Z


def _certain_theta(head: TableSampledHead, action: int) -> torch.Tensor:
    """Copies where ``action`` is every agent's certain choice under its own view:
    ``x^i_i(action) = 50`` and every other entry 0, so ``z^i_i(action) = 50``."""
    theta = torch.zeros_like(head.copies["theta"].detach())
    for i in range(N):
        theta[:, i, i, action, 0] = 50.0
    return theta


def _certain(head: TableSampledHead, action: int) -> None:
    """The same, written in place through the parameter (as an optimizer step would)."""
    with torch.no_grad():
        head.copies["theta"].copy_(_certain_theta(head, action))


def test_tables_follow_in_place_changes_and_refresh():
    fast, _, inv = _heads(True)
    inv = inv[:, :8]
    g = torch.Generator().manual_seed(0)
    _certain(fast, 3)
    assert bool((fast.sample(inv, g) == 3).all())
    _certain(fast, 1)  # in place: the version counter moves, the tables are rebuilt
    assert bool((fast.sample(inv, g) == 1).all())
    # a write through .data bypasses the version counter: stale until refresh()
    fast.copies["theta"].data.copy_(_certain_theta(fast, 2))
    assert bool((fast.sample(inv, g) == 1).all())
    fast.refresh()
    assert bool((fast.sample(inv, g) == 2).all())


def test_act_returns_the_sampled_action_and_its_log_prob():
    fast, ref, inv = _heads(True)
    inv = inv[:, :16]
    out = fast.act(inv, torch.Generator().manual_seed(5))
    assert torch.equal(out["action"], fast.sample(inv, torch.Generator().manual_seed(5)))
    logits = ref.acting_logits(inv)
    torch.testing.assert_close(out["logits"], logits)
    expected = torch.log_softmax(logits, -1).gather(-1, out["action"].unsqueeze(-1)).squeeze(-1)
    torch.testing.assert_close(out["log_prob"], expected)
    # deterministic: the mode, no uniforms drawn
    g = torch.Generator().manual_seed(5)
    state = g.get_state()
    assert torch.equal(fast.sample(inv, g, deterministic=True), logits.argmax(-1))
    assert torch.equal(g.get_state(), state)


def test_bad_arguments_name_themselves():
    fast, _, inv = _heads(True)
    with pytest.raises(ValueError, match="s_max"):
        fast.sample(inv[:, :2] + 2 * S_MAX, None)
    with pytest.raises(ValueError, match="s_max"):
        TableSampledHead(fast.copies, s_max=0.0)
    with pytest.raises(ValueError, match="sampler="):
        make_newsvendor_netpg(n_replications=2, sampler="gumbel")


def _pipeline_gradient(sampler: str, r: int) -> torch.Tensor:
    tr = make_newsvendor_netpg(
        n_replications=r, estimator="advantage", belief_init="noisy", init_std=2.0, gamma=0.6,
        seed=1, sampler=sampler,
    )  # fmt: skip
    tr.loss(tr.collector.collect())["loss_netpg"].backward()
    return torch.diagonal(-tr.copies["theta"].grad, dim1=1, dim2=2).double()


def test_pipeline_gradient_mean_matches_the_softmax_sampler():
    """Same theta (same seed), other draws: both are unbiased for the same grad u(theta)."""
    r = 3000
    g, ref = _pipeline_gradient("tables", r), _pipeline_gradient("softmax", r)
    assert not torch.equal(g, ref)  # other draws
    se = (g.var(0) / r + ref.var(0) / r).sqrt()
    z_max = float(norm.ppf(1 - 1e-3 / (2 * g[0].numel())))
    assert ((g.mean(0) - ref.mean(0)) / se).abs().max() < z_max
    # power: an estimate off by a factor 2 is rejected
    assert ((2.0 * g.mean(0) - ref.mean(0)) / se).abs().max() > z_max


def test_queue_trainer_with_tables_resumes_identically():
    """Two trainers of one seed take the same steps (the cache does not carry state)."""
    kw = dict(n_replications=3, collector="queue", sampler="tables", seed=2)
    a, b = make_newsvendor_netpg(**kw), make_newsvendor_netpg(**kw)
    for _ in range(4):
        ma, mb = a.step(), b.step()
        for k in ma.keys():
            assert torch.equal(ma[k], mb[k]), k
    assert torch.equal(a.copies["theta"], b.copies["theta"])
