"""Step sizes: ``alpha_t = alpha_0 / t^beta`` (Assumption ``as_step``) and the safe-step rules.

The pieces of math, each written once here and wrapped by
:class:`~netpg_torchrl.objectives.schedules.PolynomialDecay`,
:class:`~netpg_torchrl.objectives.schedules.NormalizedStep` and
:class:`~netpg_torchrl.trainers.NetPGTrainer`:

* :func:`step_size`: the paper's ``alpha_t = alpha_0 / t^beta`` of eq. ``eq_pg``
  (``step_rule="plain"``);
* :func:`running_sq_norm` / :func:`normalizer`: the *normalised* rule
  (``step_rule="normalized"``): the step is ``(alpha_t / s_t) hat(nabla)_i u_i`` with
  ``s_t`` the bias-corrected root-mean-square of the non-zero gradient norms of the
  iterations *before* ``t`` (an exponential moving average), so ``alpha_0`` is a length
  in parameter space whatever the env's reward scale;
* :func:`clip_factor`: optional per-agent gradient-norm clipping;
* :func:`grad_norm_growth`: the divergence test behind the trainer's warning.

What the convergence guarantee needs. Theorems ``thm_as_con`` (almost sure) and
``thm_rate`` (rate) are proved for a *common, deterministic* step size with
``alpha_t = O(1/t^beta)``, ``beta in (1/2, 1)`` (Assumption ``as_step``; ``beta = 1/2``
for the rate, which drops Robbins-Monro), and an unbiased gradient estimate
(Lemma ``lem_unb``). ``step_rule="plain"`` is exactly that. ``"normalized"`` uses the
common random step ``alpha_t / s_t``; ``s_t`` is computed from iterations ``< t`` only
(it is ``F_{t-1}``-measurable, so it factors out of the conditional expectations in
Lemma ``lem_iter`` and the step direction stays unbiased), except until a run's first
non-zero gradient, where ``s_t`` is the current norm (one effective step; no limit
statement depends on finitely many steps), and except where the cap binds (``s_t >= ||g_t|| / cap``, which
bounds the agents' mean step length by ``cap * alpha_t``, ``||g_t||`` being the mean of
the agents' gradient norms: not predictable; the argument needs it to bind
only finitely often). The theorems' steps carry over *under the condition* that
``s_t`` stays in ``[c, C]`` for constants ``0 < c <= C < inf`` (then
``alpha_t / C <= alpha_t / s_t <= alpha_t / c`` satisfies as_step's summability
conditions); ``s_t >= eps`` enforces ``c``; ``C`` holds when the gradient estimates are
almost surely bounded. With rewards bounded by ``r_max`` (Assumption ``as_bound_rew``)
``|hat Q| <= r_max / (1 - gamma^{1/2})`` whatever ``T2``, and so are ``hat V`` and the
q / advantage / TD estimates, so it comes down to an almost surely bounded score (a
tabular or linear softmax on bounded features; Assumption ``as_bound_logp`` bounds only
its moments, and an MLP's score grows with its weights); a learned baseline's output
is not bounded a priori. ``C`` is not guaranteed otherwise. This extension to predictable steps is the standard stochastic-approximation
argument, not a result stated in the paper. Clipping (:func:`clip_factor`) depends on
the current estimate, so whenever it binds the step's mean is no longer the gradient:
it keeps the guarantee only if it never binds (``max_grad_norm >= sup ||hat nabla_i u_i||``).
"""

from __future__ import annotations

import torch

__all__ = [
    "STEP_RULES",
    "check_beta",
    "check_step_rule",
    "clip_factor",
    "grad_norm_growth",
    "normalizer",
    "running_sq_norm",
    "step_size",
]

#: The step rules of :class:`~netpg_torchrl.trainers.NetPGTrainer`.
STEP_RULES: tuple[str, ...] = ("plain", "normalized")


def check_beta(beta: float, *, allow_half: bool = True) -> float:
    """Assumption ``as_step`` asks ``beta`` in ``(1/2, 1)``; ``beta = 1/2`` gives the rate of
    Theorem ``thm_rate`` (it drops Robbins-Monro, so no almost-sure guarantee)."""
    beta = float(beta)
    low_ok = beta >= 0.5 if allow_half else beta > 0.5
    if not (low_ok and beta < 1.0):
        lo = "[1/2" if allow_half else "(1/2"
        raise ValueError(f"beta={beta} must lie in {lo}, 1) (Assumption as_step).")
    return beta


def check_step_rule(step_rule: str) -> str:
    """``step_rule`` if it is one of :data:`STEP_RULES`, else a ``ValueError`` naming them."""
    if step_rule not in STEP_RULES:
        raise ValueError(
            f"step_rule={step_rule!r} must be one of {list(STEP_RULES)}: 'plain' for the "
            "paper's alpha_t = alpha0 / t^beta, 'normalized' for alpha_t / s_t with s_t the "
            "running scale of the gradient norm."
        )
    return step_rule


def step_size(alpha0, t, beta):
    """``alpha_t = alpha_0 * (1 / t^beta)`` for iterations ``t = 1, 2, ...`` (floats or tensors).

    Written as a product with ``1 / t^beta`` because that is what
    :class:`~netpg_torchrl.objectives.PolynomialDecay` (a ``LambdaLR``) computes, so the
    TorchRL path and the fused engine use the same numbers.
    """
    return alpha0 * (1.0 / t**beta)


def running_sq_norm(avg: torch.Tensor, grad_norm: torch.Tensor, decay: float) -> torch.Tensor:
    """One step of the moving average of squared gradient norms: ``decay * avg + (1 - decay) * n^2``.

    ``avg`` starts at zero; :func:`normalizer` removes the start's bias. Runs whose
    gradient is exactly zero (no valid sample this iteration) keep their ``avg``: a zero
    says nothing about the gradient's scale, and counting it would shrink ``s_t``.
    """
    return torch.where(grad_norm > 0, decay * avg + (1.0 - decay) * grad_norm.square(), avg)


def normalizer(
    avg: torch.Tensor,
    n_seen: torch.Tensor,
    grad_norm: torch.Tensor,
    decay: float,
    eps: float,
    cap: float | None,
) -> torch.Tensor:
    """``s_t``: the step of iteration ``t`` is ``alpha_t / s_t`` times the gradient.

    ``s_t = max(sqrt(avg / (1 - decay^n_seen)), grad_norm / cap, eps)`` from the
    ``n_seen`` earlier non-zero gradient norms folded into ``avg`` by
    :func:`running_sq_norm` (bias-corrected as in Adam); where ``n_seen = 0`` the first
    term is ``grad_norm``, the current norm. The ``cap`` term (``None``: none) bounds the
    step: ``(alpha_t / s_t) * grad_norm <= cap * alpha_t`` whatever the history (with
    ``grad_norm`` the agents' mean norm, so this bounds the mean step; one agent's step
    can be up to ``N`` times longer), e.g.
    after a run of near-zero gradients; it uses the current norm, so it is not
    predictable and biases the step's mean in the iterations where it binds (only when
    this iteration's norm exceeds ``cap`` times the running scale). Shapes: ``avg``,
    ``n_seen`` and ``grad_norm`` ``[*R]`` (one scale per run, common to its agents).
    """
    corr = 1.0 - torch.pow(decay, n_seen.to(avg.dtype))
    past = (avg / corr.clamp_min(torch.finfo(avg.dtype).tiny)).sqrt()
    rms = torch.where(n_seen > 0, past, grad_norm)
    if cap is not None:
        rms = torch.maximum(rms, grad_norm / cap)
    return rms.clamp_min(eps)


def clip_factor(norms: torch.Tensor, max_norm: float) -> torch.Tensor:
    """``min(1, max_norm / ||g||)`` elementwise (``1`` where ``||g|| = 0``): the factor that
    clips each gradient of norm ``norms`` to at most ``max_norm``."""
    return (max_norm / norms.clamp_min(torch.finfo(norms.dtype).tiny)).clamp_max(1.0)


def grad_norm_growth(history: torch.Tensor) -> torch.Tensor:
    """How many times the gradient norm grew within ``history`` ``[k, *R]`` (oldest first).

    ``history[-1] / exp(mean(log(history[:-1])))`` ``[*R]``: the last norm over the
    geometric mean of the ones before it in the window (``1`` with ``k < 2`` or where
    the last norm is 0; ``inf`` where an earlier norm is 0 and the last is not). The
    geometric mean tolerates the heavy tails of single-sample norms (one near-zero or
    one large estimate moves it little), while a too-large step shows at once as a
    jump of the last norm (the policies leap towards near-deterministic ones; their
    gradients may vanish again afterwards, so no smoothing of the last norm).
    Calibration (means over 2-4 runs; ``make_dropin_netpg``): stable settings stayed
    below 7 over 10-30 iterations, diverging ones reached 11-200.
    """
    if history.shape[0] < 2:
        return torch.ones(history.shape[1:], dtype=history.dtype, device=history.device)
    last = history[-1]
    reference = history[:-1].log().mean(0).exp()
    ratio = last / reference
    return torch.where(last == 0, torch.ones_like(ratio), ratio)
