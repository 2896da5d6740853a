"""Coupled Gaussian policies for continuous actions (eq. ``eq_policy`` per action dim).

The paper's policy class covers continuous actions ("Gaussian and softmax policies",
Section II). For holder ``h`` (using its copies ``hat(theta)^h``) the mean of agent
``n``'s Gaussian is, per action dimension ``m``,

    mu^h_n(m) = x^h_n(m) - mellowmax_{j != n} x^h_j(m),     x^h_j = f_{hat(theta)^h_j}(obs_j)

(the same coupling as :class:`~netpg_torchrl.modules.CoupledCategoricalHead`, with
the paper's ``1/(N-1)`` normalisation), and its standard deviation is
``exp(hat(log_std)^h_n)``, a state-independent leaf of the copies. Agent ``i`` acts
with its own view ``(mu^i_i, sigma^i_i)``. The independent variant uses
``mu_i = x_i`` with ``theta_i`` only.

**What the coupling cannot express.** A mellowmax is at least the mean, so under every
view ``sum_n mu^h_n(m) <= 0`` at every state: in each action dimension at least one
agent's mean is ``<= 0``: no joint policy in which every agent's mean is positive in
the same dimension is in the class (``tests/test_balance_variants.py``). That suits games where agents
should do different things (the newsvendor's supply phases); on a coordination task
such as VMAS balance, where every agent pushing up is what pays, use
``coupled=False`` (``benchmarks/results/baselines/balance_pilots/results.md``).

Bounded actions (``low``/``high`` given) are squashed:
``a = c + s * tanh(u)``, ``u ~ N(mu, sigma^2)``, ``c = (high + low) / 2``,
``s = (high - low) / 2``, with the change-of-variables correction

    log pi(a) = log N(u; mu, sigma) - sum_m log(s_m (1 - tanh(u_m)^2)),   u = atanh((a - c) / s).

The correction does not depend on the parameters, so the score
``grad log pi(a)`` is exactly the Gaussian score at ``u``: squashing adds no bias
to the estimator of eq. ``eq_def_sg``. (``u`` is recovered from ``a`` in float64;
only an action within float32 rounding of a bound, i.e. ``|u| > ~8``, is clipped.)

Two optional safeguards (off by default, both smooth in the parameters away
from the bounds, so the score stays a plain Gaussian score):

* ``loc_bound=c``: the mean is ``c * tanh(mu / c)`` (identity near 0). With a
  squashed head, ``c = 3`` keeps the pre-tanh mean where ``tanh`` is not
  saturated: beyond that, float32 actions round onto the bound and a large
  policy-gradient step can blow up the score.
* ``log_std_bounds=(lo, hi)``: ``log sigma`` is clamped to ``[lo, hi]``.

Copies layout: ``TensorDict({"net": <features parameters>, "log_std": [*R, N, N, A]},
batch_size=[*R, N, N])``; see :mod:`netpg_torchrl.modules.beliefs`.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictParams
from torch import nn

from netpg_torchrl.functional.policy import coupled_logits, own_coupled_logits
from netpg_torchrl.modules.beliefs import _check_square, grad_to_diagonal, true_parameters

__all__ = ["CoupledGaussianHead", "squash", "unsquash", "tanh_log_det_jacobian"]

_LOG_SQRT_2PI = 0.5 * math.log(2 * math.pi)


def squash(u: torch.Tensor, low: torch.Tensor, high: torch.Tensor) -> torch.Tensor:
    """``c + s * tanh(u)``: maps ``R`` onto ``(low, high)``."""
    return (high + low) / 2 + (high - low) / 2 * torch.tanh(u)


def unsquash(a: torch.Tensor, low: torch.Tensor, high: torch.Tensor) -> torch.Tensor:
    """``atanh((a - c) / s)`` in float64, clipped just inside ``(-1, 1)``; returns ``a``'s dtype."""
    a64, lo, hi = a.double(), low.double(), high.double()
    y = (2 * a64 - (hi + lo)) / (hi - lo)
    eps = torch.finfo(a.dtype).eps
    return torch.atanh(y.clamp(-1 + eps, 1 - eps)).to(a.dtype)


def tanh_log_det_jacobian(u: torch.Tensor, low: torch.Tensor, high: torch.Tensor) -> torch.Tensor:
    """``log |d squash / du|`` per dim: ``log s + 2 (log 2 - u - softplus(-2u))`` (stable)."""
    return torch.log((high - low) / 2) + 2 * (
        math.log(2.0) - u - torch.nn.functional.softplus(-2 * u)
    )


def _normal_log_prob(x: torch.Tensor, loc: torch.Tensor, log_std: torch.Tensor) -> torch.Tensor:
    return -0.5 * ((x - loc) * torch.exp(-log_std)) ** 2 - log_std - _LOG_SQRT_2PI


def _diag_agents(x: torch.Tensor) -> torch.Tensor:
    """``[..., N_h, N_o, A] -> [..., N, A]``: the entries with holder == owner."""
    return torch.diagonal(x, dim1=-3, dim2=-2).movedim(-1, -2)


class CoupledGaussianHead(nn.Module):
    """Gaussian (optionally tanh-squashed) policies of every agent from parameter copies.

    Same interface as :class:`~netpg_torchrl.modules.CoupledCategoricalHead`:
    :meth:`act` (action, log-density, ``loc``, ``scale``) and :meth:`sample` (the same
    action alone) for the collector, :meth:`holder_log_prob_sum` for the loss. The
    mean's coupling is :func:`~netpg_torchrl.functional.policy.coupled_logits` /
    :func:`~netpg_torchrl.functional.policy.own_coupled_logits`, per action dim.

    Args:
        copies: batch dims ``[*R, N, N]`` with entries ``"net"`` (the parameters of
            ``features``) and ``"log_std"`` (``[*R, N, N, A]``). Wrapped in a
            ``TensorDictParams`` so optimisers see its leaves.
        features: the feature map ``f`` producing ``A`` outputs per agent (e.g.
            :class:`~netpg_torchrl.modules.MLPFeatures`).
        coupled: ``False`` gives independent policies (no mellowmax term).
        low, high: action bounds broadcastable to ``[N, A]`` (e.g. the env spec's
            ``space.low`` without the batch dims). Both or neither; with them the
            Gaussian is tanh-squashed onto ``(low, high)``.
        loc_bound: soft bound ``c`` on the (pre-squash) mean, or ``None``.
        log_std_bounds: ``(lo, hi)`` clamp of ``log sigma``, or ``None``.
    """

    #: what :meth:`act` returns besides ``action`` and ``log_prob`` (the policy writes
    #: each under ``(group, name)`` and declares it in its ``out_keys``)
    extra_outputs: tuple[str, ...] = ("loc", "scale")
    #: what :meth:`distribution_params` returns
    distribution_keys: tuple[str, ...] = ("loc", "scale")

    def __init__(
        self,
        copies: TensorDictBase,
        *,
        features: nn.Module,
        coupled: bool = True,
        low: torch.Tensor | float | None = None,
        high: torch.Tensor | float | None = None,
        loc_bound: float | None = None,
        log_std_bounds: tuple[float, float] | None = None,
    ):
        super().__init__()
        _check_square(copies)
        for key in ("net", "log_std"):
            if key not in copies.keys():
                raise KeyError(
                    f"CoupledGaussianHead needs the entry {key!r} in the copies; got "
                    f"{sorted(copies.keys())}. Build them as TensorDict({{'net': params, "
                    "'log_std': log_std}}, batch_size=[*R, N, N])."
                )
        log_std = copies.get("log_std")
        if not isinstance(log_std, torch.Tensor) or log_std.ndim != copies.batch_dims + 1:
            raise ValueError(
                f"copies['log_std'] must have shape [*R, N, N, A]; got "
                f"{tuple(getattr(log_std, 'shape', ()))} for batch_size {tuple(copies.batch_size)}."
            )
        if (low is None) != (high is None):
            raise ValueError("pass both low= and high= (bounded actions) or neither (unbounded).")
        if loc_bound is not None and not loc_bound > 0:
            raise ValueError(f"loc_bound={loc_bound} must be positive (or None).")
        if log_std_bounds is not None and not log_std_bounds[0] < log_std_bounds[1]:
            raise ValueError(f"log_std_bounds={log_std_bounds} must be (lo, hi) with lo < hi.")
        if not isinstance(copies, TensorDictParams):
            copies = TensorDictParams(copies)
        self.copies = copies
        self.features = features
        self.coupled = bool(coupled)
        self.loc_bound = None if loc_bound is None else float(loc_bound)
        self.log_std_bounds = None if log_std_bounds is None else tuple(map(float, log_std_bounds))
        self.bounded = low is not None
        if self.bounded:
            lo = torch.as_tensor(low, dtype=log_std.dtype)
            hi = torch.as_tensor(high, dtype=log_std.dtype)
            if not bool((hi > lo).all()):
                raise ValueError("every action bound needs high > low.")
            self.register_buffer("low", lo)
            self.register_buffer("high", hi)
        else:
            self.low = self.high = None

    @property
    def n_agents(self) -> int:
        return self.copies.batch_size[-1]

    @property
    def action_dim(self) -> int:
        return self.copies.get("log_std").shape[-1]

    @property
    def replication_shape(self) -> torch.Size:
        return self.copies.batch_size[:-2]

    def _lanes_view(self, p: torch.Tensor, n_lane_dims: int) -> torch.Tensor:
        # [*R, *A, act] -> [*R, 1 (per lane dim), *A, act]: broadcasts against the lanes
        nr = len(self.replication_shape)
        return p.reshape(*p.shape[:nr], *([1] * n_lane_dims), *p.shape[nr:])

    def _bound(self, loc: torch.Tensor, log_std: torch.Tensor):
        if self.loc_bound is not None:
            loc = self.loc_bound * torch.tanh(loc / self.loc_bound)
        if self.log_std_bounds is not None:
            log_std = log_std.clamp(*self.log_std_bounds)
        return loc, log_std

    def _n_lane_dims(self, obs: torch.Tensor) -> int:
        return obs.ndim - len(self.replication_shape) - 2

    def acting_params(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Agent ``i``'s own ``(mu^i_i, log sigma^i_i)``, each ``[*R, *L, N, A]``."""
        nr, nl = len(self.replication_shape), self._n_lane_dims(obs)
        if not self.coupled:
            own = true_parameters(self.copies)
            loc = self.features(own.get("net"), obs, nr)
            return self._bound(loc, self._lanes_view(own.get("log_std"), nl).expand_as(loc))
        x = self.features(self.copies.get("net"), obs, nr)  # [*R, *L, N_h, N_o, A]
        loc = own_coupled_logits(x)
        log_std = _diag_agents(self._lanes_view(self.copies.get("log_std"), nl))
        return self._bound(loc, log_std.expand_as(loc))

    def true_params(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(mu_n, log sigma_n)`` with every belief replaced by its owner's parameters, ``[*R, *L, N, A]``.

        ``mu_n = x_n - mellowmax_{j != n} x_j``, ``x_j = f_{theta_j}(obs_j)``, and
        ``sigma_n`` from ``theta_n``'s own ``log_std`` (eq. ``eq_policy`` at exact
        beliefs, the same bounds as :meth:`acting_params`): what :meth:`acting_params`
        returns for copies built with ``make_belief_copies(true_parameters(copies),
        init="exact")``. Independent policies ignore beliefs: equal to :meth:`acting_params`.
        """
        nr, nl = len(self.replication_shape), self._n_lane_dims(obs)
        own = true_parameters(self.copies)
        x = self.features(own.get("net"), obs, nr)  # [*R, *L, N, A]
        loc = coupled_logits(x, dim=-2) if self.coupled else x
        return self._bound(loc, self._lanes_view(own.get("log_std"), nl).expand_as(loc))

    def distribution_params(
        self, obs: torch.Tensor, *, exact_beliefs: bool = False
    ) -> dict[str, torch.Tensor]:
        """Each agent's Gaussian at ``obs``: ``loc`` and ``scale``, ``[*R, *L, N, A]``.

        ``exact_beliefs=False``: agent ``i``'s own view (:meth:`acting_params`, what
        :meth:`act` samples from); ``True``: :meth:`true_params`. For a bounded head these
        are the parameters *before* squashing: the action is ``c + s * tanh(u)``,
        ``u ~ N(loc, scale^2)`` (see :meth:`torch_distribution`). Draws no random
        numbers; differentiable (wrap in ``torch.no_grad()`` to only read).
        """
        loc, log_std = self.true_params(obs) if exact_beliefs else self.acting_params(obs)
        return {"loc": loc, "scale": torch.exp(log_std)}

    def torch_distribution(self, params: dict) -> torch.distributions.Distribution:
        """The action's distribution from :meth:`distribution_params`: batch ``[*R, *L, N]``, event ``[A]``.

        ``Independent(Normal(loc, scale), 1)``; a bounded head's is that Normal pushed
        through ``tanh`` and the affine map onto ``(low, high)`` (the density
        :meth:`act` reports).
        """
        base = torch.distributions.Normal(params["loc"], params["scale"], validate_args=False)
        if self.bounded:
            c, s = (self.high + self.low) / 2, (self.high - self.low) / 2
            base = torch.distributions.TransformedDistribution(
                base,
                [
                    torch.distributions.TanhTransform(cache_size=1),
                    torch.distributions.AffineTransform(c, s),
                ],
                validate_args=False,
            )
        return torch.distributions.Independent(base, 1, validate_args=False)

    def holder_params(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(mu^h_n, log sigma^h_n)`` for every holder ``h``, agent ``n``: ``[*R, *L, N_h, N_n, A]``.

        Gradients reach only the holders' own parameters (the diagonal of the copies).
        """
        nr, nl = len(self.replication_shape), self._n_lane_dims(obs)
        copies = grad_to_diagonal(self.copies)
        x = self.features(copies.get("net"), obs, nr)
        loc = coupled_logits(x, dim=-2) if self.coupled else x
        return self._bound(loc, self._lanes_view(copies.get("log_std"), nl).expand_as(loc))

    def _log_prob(self, action: torch.Tensor, loc: torch.Tensor, log_std: torch.Tensor):
        """``sum_m log pi(a_m)`` over the last dim; ``action`` broadcasts against ``loc``."""
        if not self.bounded:
            return _normal_log_prob(action, loc, log_std).sum(-1)
        u = unsquash(action, self.low, self.high)
        logp = _normal_log_prob(u, loc, log_std) - tanh_log_det_jacobian(u, self.low, self.high)
        return logp.sum(-1)

    def holder_log_prob_sum(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """``sum_n log pi_n(a_n | s)`` as holder ``h`` computes it, ``[*R, *L, N_h]``.

        For independent policies only ``log pi_h(a_h)`` is computed (same gradient).
        """
        if not self.coupled:
            nr, nl = len(self.replication_shape), self._n_lane_dims(obs)
            own = true_parameters(self.copies)
            loc = self.features(own.get("net"), obs, nr)
            loc, log_std = self._bound(loc, self._lanes_view(own.get("log_std"), nl))
            return self._log_prob(action, loc, log_std)
        loc, log_std = self.holder_params(obs)  # [*R, *L, N_h, N_n, A]
        return self._log_prob(action.unsqueeze(-3), loc, log_std).sum(-1)

    def act(
        self, obs: torch.Tensor, generator: torch.Generator | None, deterministic: bool = False
    ) -> dict[str, torch.Tensor]:
        """Each agent's action from its own view; one normal draw per agent and dim from ``generator``.

        Returns ``action`` and ``log_prob`` (``[*B, N, A]`` and ``[*B, N]``) and the
        Gaussian's ``loc`` and ``scale`` (before squashing).
        """
        loc, log_std = self.acting_params(obs)
        scale = torch.exp(log_std)
        u = self._pre_squash(loc, scale, generator, deterministic)
        if self.bounded:
            action = squash(u, self.low, self.high)
            logp = _normal_log_prob(u, loc, log_std) - tanh_log_det_jacobian(u, self.low, self.high)
            log_prob = logp.sum(-1)
        else:
            action, log_prob = u, _normal_log_prob(u, loc, log_std).sum(-1)
        return {"action": action, "log_prob": log_prob, "loc": loc, "scale": scale}

    def sample(
        self, obs: torch.Tensor, generator: torch.Generator | None, deterministic: bool = False
    ) -> torch.Tensor:
        """The ``action`` of :meth:`act` alone, ``[*B, N, A]``: no log-density computed.

        ``loc``, ``scale`` of the acting view, one normal draw per agent and dim (none
        with ``deterministic``) and the squash of bounded heads: the same operations on
        the same values as :meth:`act`, so for the same ``generator`` state the action is
        ``torch.equal`` to :meth:`act`'s and ``generator`` ends in the same state.
        """
        loc, log_std = self.acting_params(obs)
        u = self._pre_squash(loc, torch.exp(log_std), generator, deterministic)
        return squash(u, self.low, self.high) if self.bounded else u

    @staticmethod
    def _pre_squash(
        loc: torch.Tensor,
        scale: torch.Tensor,
        generator: torch.Generator | None,
        deterministic: bool,
    ) -> torch.Tensor:
        # the one place act() and sample() draw: they stay bit-identical by construction
        if deterministic:
            return loc
        noise = torch.randn(loc.shape, generator=generator, device=loc.device, dtype=loc.dtype)
        return loc + scale * noise
