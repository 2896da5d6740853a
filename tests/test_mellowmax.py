"""The mellowmax operator of eq. ``eq_policy``: values, masks, stability, errors."""

from __future__ import annotations

import itertools
import math

import pytest
import torch

from netpg_torchrl.modules import mellowmax, mellowmax_others


def _gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _slow_mellowmax(values: list[float]) -> float:
    """``log(mean(exp(x)))`` with Python floats: the definition, no tricks."""
    return math.log(sum(math.exp(v) for v in values) / len(values))


def _slices(shape: tuple[int, ...], dim: int):
    """Index tuples selecting every 1-d slice along ``dim`` (``None`` marks the slice dim)."""
    others = [range(s) if d != dim else [None] for d, s in enumerate(shape)]
    yield from itertools.product(*others)


def _take(x: torch.Tensor, idx: tuple, dim: int) -> torch.Tensor:
    return x[tuple(slice(None) if d == dim else i for d, i in enumerate(idx))]


@pytest.mark.parametrize("dim", [0, 1, 2, -1])
def test_mellowmax_matches_log_mean_exp_loop(dim):
    x = torch.randn(3, 4, 5, generator=_gen(), dtype=torch.float64) * 3
    out = mellowmax(x, dim)
    d = dim % x.ndim
    assert out.shape == x.shape[:d] + x.shape[d + 1 :]
    for idx in _slices(tuple(x.shape), d):
        expected = _slow_mellowmax(_take(x, idx, d).tolist())
        got = out[tuple(i for i in idx if i is not None)]
        assert got.item() == pytest.approx(expected, rel=1e-12, abs=1e-12)


def test_mellowmax_lies_between_mean_and_max():
    # Jensen: mean(x) <= log mean exp(x) <= max(x); the ends are reached for constants.
    x = torch.randn(50, 6, generator=_gen(1), dtype=torch.float64)
    mm = mellowmax(x, -1)
    assert (mm >= x.mean(-1) - 1e-12).all() and (mm <= x.amax(-1) + 1e-12).all()
    c = torch.full((4, 6), 2.5, dtype=torch.float64)
    torch.testing.assert_close(mellowmax(c, -1), torch.full((4,), 2.5, dtype=torch.float64))


def test_masked_mellowmax_uses_only_kept_entries_and_their_count():
    g = _gen(2)
    x = torch.randn(4, 3, 6, generator=g, dtype=torch.float64)
    mask = torch.rand(4, 3, 6, generator=g) < 0.5
    mask[..., 0] = True  # no empty slice
    out = mellowmax(x, -1, mask=mask)
    for a, b in itertools.product(range(4), range(3)):
        kept = x[a, b][mask[a, b]].tolist()
        assert out[a, b].item() == pytest.approx(_slow_mellowmax(kept), rel=1e-12)


def test_masked_mellowmax_broadcasts_mask_and_gradient_is_zero_off_mask():
    x = torch.randn(5, 4, generator=_gen(3), dtype=torch.float64, requires_grad=True)
    mask = torch.tensor([True, False, True, True])  # broadcast over the 5 rows
    out = mellowmax(x, -1, mask=mask)
    torch.testing.assert_close(out, mellowmax(x[:, mask], -1))
    out.sum().backward()
    # d mellowmax / d x_j = softmax over the kept entries; masked entries get 0, not NaN.
    expected = torch.zeros(5, 4, dtype=torch.float64)
    expected[:, mask] = torch.softmax(x.detach()[:, mask], -1)
    torch.testing.assert_close(x.grad, expected)


@pytest.mark.parametrize("dim", [0, 1, -2])
def test_mellowmax_others_matches_explicit_loop(dim):
    x = torch.randn(4, 5, 3, generator=_gen(4), dtype=torch.float64)
    out = mellowmax_others(x, dim=dim)
    assert out.shape == x.shape
    d = dim % x.ndim
    n = x.shape[d]
    for k in range(n):
        others = torch.cat([x.narrow(d, j, 1) for j in range(n) if j != k], d)
        expected = torch.logsumexp(others, d) - math.log(n - 1)
        torch.testing.assert_close(out.select(d, k), expected)


def test_mellowmax_others_two_agents_is_the_other_entry():
    # With N = 2 the mellowmax over {j != n} is just x_{1-n}.
    x = torch.randn(7, 2, 3, generator=_gen(5), dtype=torch.float64)
    torch.testing.assert_close(mellowmax_others(x, dim=-2), x.flip(-2))


@pytest.mark.parametrize("big", [1e4, -1e4])
def test_stable_for_huge_inputs(big):
    # exp(1e4) overflows even in float64; log-sum-exp must still give the exact
    # shift-equivariant answer mellowmax(x + c) = c + mellowmax(x).
    small = torch.randn(3, 5, generator=_gen(6), dtype=torch.float64)
    x = small + big
    for dtype, tol in [(torch.float64, 1e-9), (torch.float32, 5e-3)]:
        out = mellowmax(x.to(dtype), -1)
        assert torch.isfinite(out).all()
        torch.testing.assert_close(out.double(), big + mellowmax(small, -1), rtol=0, atol=tol)
        others = mellowmax_others(x.to(dtype), dim=-1)
        assert torch.isfinite(others).all()
        torch.testing.assert_close(
            others.double(), big + mellowmax_others(small, dim=-1), rtol=0, atol=tol
        )
    masked = mellowmax(x, -1, mask=torch.tensor([True, True, False, True, False]))
    torch.testing.assert_close(masked, big + mellowmax(small[:, [0, 1, 3]], -1), rtol=0, atol=1e-9)


def test_stable_for_huge_spread_gradient_finite():
    # One entry dominates by 1e4: mellowmax -> that entry - log(n); gradients stay finite.
    x = torch.tensor([[1e4, 0.0, -1e4, 5.0]], dtype=torch.float64, requires_grad=True)
    out = mellowmax(x, -1)
    assert out.item() == pytest.approx(1e4 - math.log(4))
    out.sum().backward()
    torch.testing.assert_close(x.grad, torch.tensor([[1.0, 0.0, 0.0, 0.0]], dtype=torch.float64))
    y = x.detach().clone().requires_grad_()
    mellowmax_others(y, dim=-1).sum().backward()
    assert torch.isfinite(y.grad).all()


def test_empty_mask_slice_raises():
    x = torch.zeros(2, 3)
    mask = torch.tensor([[True, False, False], [False, False, False]])
    with pytest.raises(ValueError, match="empty slice"):
        mellowmax(x, -1, mask=mask)


@pytest.mark.parametrize("n", [0, 1])
def test_mellowmax_others_needs_two_entries(n):
    with pytest.raises(ValueError, match=f"at least 2 entries along dim -2, got {n}"):
        mellowmax_others(torch.zeros(3, n, 4), dim=-2)


# ------------------------------------------- the coupled logits of eq. eq_policy
def _slow_view(x: torch.Tensor, h: int, n: int) -> torch.Tensor:
    """``x^h_n - log(1/(N-1) sum_{j != n} exp x^h_j)`` for one holder and agent, ``[K]``."""
    others = [torch.exp(x[h, j]) for j in range(x.shape[0]) if j != n]
    return x[h, n] - torch.log(sum(others) / (x.shape[0] - 1))


@pytest.mark.parametrize("n", [2, 4])
def test_coupled_logits_and_own_view_match_eq_policy_loop(n):
    from netpg_torchrl.functional.policy import (
        coupled_logits,
        own_coupled_logits,
        own_mellowmax_others,
    )

    x = torch.randn(3, 2, n, n, 5, generator=_gen(7), dtype=torch.float64) * 3
    z = coupled_logits(x, dim=-2)
    own = own_coupled_logits(x)
    assert z.shape == x.shape and own.shape == (3, 2, n, 5)
    for r, lane, h in itertools.product(range(3), range(2), range(n)):
        for a in range(n):
            torch.testing.assert_close(z[r, lane, h, a], _slow_view(x[r, lane], h, a))
        torch.testing.assert_close(own[r, lane, h], _slow_view(x[r, lane], h, h))
        expected = x[r, lane, h, h] - _slow_view(x[r, lane], h, h)
        torch.testing.assert_close(own_mellowmax_others(x)[r, lane, h], expected)
    # the acting view is the diagonal of every holder's view
    torch.testing.assert_close(own, torch.diagonal(z, dim1=-3, dim2=-2).movedim(-1, -2))


def test_coupled_logits_keep_the_mellowmax_arithmetic():
    from netpg_torchrl.functional.policy import coupled_logits

    x = torch.randn(2, 4, 4, 3, generator=_gen(8))
    assert torch.equal(coupled_logits(x, dim=-2), x - mellowmax_others(x, dim=-2))


@pytest.mark.parametrize("shape", [(3, 1, 1, 2), (3, 4, 2), (2, 5)])
def test_own_view_needs_square_holder_owner_dims(shape):
    from netpg_torchrl.functional.policy import own_coupled_logits

    with pytest.raises(ValueError, match=r"\[\.\.\., N, N, K\] with N >= 2"):
        own_coupled_logits(torch.zeros(shape))


def test_holder_coupled_logits_equal_own_coupled_logits_row_by_row():
    from netpg_torchrl.functional.policy import holder_coupled_logits, own_coupled_logits

    x = torch.randn(2, 4, 4, 3, generator=torch.Generator().manual_seed(0))
    own = own_coupled_logits(x)
    for i in range(4):
        assert torch.equal(holder_coupled_logits(x[..., i, :, :], i), own[..., i, :])
    with pytest.raises(ValueError, match="holder=4"):
        holder_coupled_logits(x[..., 0, :, :], 4)
