"""Time-limit truncation in the two-horizon collector: what a cut return becomes.

The estimator of Algorithm ``alg_est_PG`` is for the *infinite-horizon* discounted
game: ``hat Q`` (eq. ``eq_r_info``) sums ``gamma^{k/2} r_{T1+k}`` for
``k = 0 .. T2`` and the value rollouts (eq. ``eq_r_info_1``, ``eq_r_end_2``) sum
the same way from ``s_T1`` / ``s_{T1+1}``; ``s_T1`` itself needs the process to run
``T1`` steps. A TorchRL env's ``truncated`` flag (a time limit) stops the episode
*without* the process having ended, so a window cut by it is not a sample of the
sum the paper's Lemma ``lem_q_unb`` is about. ``terminated`` is different: the
absorbing terminal state has zero reward and value, so a window that ends there is
complete.

``truncation=`` of :class:`~netpg_torchrl.collectors.TwoHorizonCollector`:

``"extend"``
    Raise every TorchRL :class:`~torchrl.envs.StepCounter` time limit found in the
    env's transforms to more than the rollout's length for the duration of one
    :meth:`collect` (restored afterwards). Exact: the process is the same Markov
    chain with no time limit, so every window is complete and the estimate is
    unbiased whenever the env's dynamics and rewards do not depend on the step
    count (the time-homogeneous game the paper's objective refers to). Other
    truncation sources (a limit inside the base env) are then handled as ``"drop"``.
``"continue"``
    Reset a truncated lane *to its own current state* (``env.reset(td,
    set_state=True)``, ``"_reset"`` mask = the truncated lanes): its episode step
    counter restarts, the process continues from the same state. Exact (unbiased)
    when ``state_keys`` hold the full Markov state and the dynamics do not depend
    on the step count. Needs reset-to-state (see
    :func:`~netpg_torchrl.collectors.state.resolve_state_keys`).
``"drop"``
    A sample whose ``s_T1`` or any of its return windows was cut gets
    ``valid = False`` (zero gradient) and ``cut = True``. Biased, but visibly: the
    kept samples are those whose ``T1 + T2`` fit before the limit, i.e. early
    states and short windows. No unbiased correction of that selection exists
    without the rewards past the limit. (Bootstrapping the missing tail with a
    learned baseline is another option, biased by the baseline's error; the
    collector does not do it.)
``"terminate"``
    The naive treatment, kept only as an explicit option (and negative control):
    truncation is treated as termination, a cut window is used as if complete
    (``valid`` stays True, ``cut = True`` records it); a main lane truncated before
    ``T1`` is ``valid = False`` as for termination.
``"auto"`` (default)
    ``"extend"`` for the StepCounters found, plus ``"continue"`` for any other
    truncation when the env supports reset-to-state, else ``"drop"`` for it.
"""

from __future__ import annotations

import contextlib
import numbers
from collections.abc import Iterator
from dataclasses import dataclass

from torchrl.envs import EnvBase, StepCounter, TransformedEnv
from torchrl.envs.transforms import Compose

__all__ = [
    "TRUNCATIONS",
    "TruncationPlan",
    "describe_time_limit",
    "find_step_counters",
    "plan_truncation",
    "raised_time_limits",
]

TRUNCATIONS: tuple[str, ...] = ("auto", "continue", "extend", "drop", "terminate")


@dataclass(frozen=True)
class TruncationPlan:
    """How the collector treats ``truncated`` (see the module docstring).

    ``naive``: truncation is termination (``"terminate"``). Otherwise
    ``counters`` are raised for each rollout (``"extend"``) and ``continue_lanes``
    says whether any remaining truncated lane is reset to its own state
    (``"continue"``) or its open windows are cut (``"drop"``).
    """

    mode: str
    naive: bool
    counters: tuple[StepCounter, ...]
    continue_lanes: bool


def find_step_counters(env: EnvBase) -> tuple[StepCounter, ...]:
    """Every :class:`StepCounter` with a ``max_steps`` in ``env``'s transform chain.

    Walks nested ``TransformedEnv`` s and ``Compose`` s. Transforms inside the
    sub-envs of a ``SerialEnv`` / ``ParallelEnv`` are not reached.
    """
    found: list[StepCounter] = []
    while isinstance(env, TransformedEnv):
        stack = [env.transform]
        while stack:
            t = stack.pop()
            if isinstance(t, Compose):
                stack.extend(reversed(list(t.transforms)))
            elif isinstance(t, StepCounter) and t.max_steps is not None:
                found.append(t)
        env = env.base_env
    return tuple(found)


def describe_time_limit(env: EnvBase) -> str | None:
    """The env's time limit(s) in words, or ``None`` if none can be found.

    StepCounters in the transforms and an integer ``max_steps`` attribute of the
    env or of its base env(s) (as ``NewsvendorEnv(max_steps=...)``, ``VmasEnv``).
    """
    parts = [f"StepCounter(max_steps={c.max_steps})" for c in find_step_counters(env)]
    e = env
    while e is not None:
        m = e.__dict__.get("max_steps", None)
        if isinstance(m, numbers.Integral) and not isinstance(m, bool):
            parts.append(f"{type(e).__name__}(max_steps={int(m)})")
        e = e.__dict__.get("base_env", None) if isinstance(e, TransformedEnv) else None
    return ", ".join(parts) if parts else None


def plan_truncation(env: EnvBase, truncation: str, *, restorable: bool) -> TruncationPlan:
    """Resolve ``truncation=`` against ``env`` (``restorable``: reset-to-state works).

    Raises a ``ValueError`` naming the argument when the requested handling cannot
    run on ``env``.
    """
    if truncation not in TRUNCATIONS:
        raise ValueError(f"truncation={truncation!r} is not one of {TRUNCATIONS}.")
    name = type(env).__name__
    if truncation == "terminate":
        return TruncationPlan("terminate", True, (), False)
    if truncation == "drop":
        return TruncationPlan("drop", False, (), False)
    counters = find_step_counters(env)
    if truncation == "extend":
        if not counters:
            raise ValueError(
                f"truncation='extend' raises TorchRL StepCounter(max_steps=...) time limits, but "
                f"{name} has none in its transforms. Use truncation='continue' (envs with "
                "reset-to-state), 'drop' or 'auto'."
            )
        return TruncationPlan("extend", False, counters, False)
    if truncation == "continue":
        if not restorable:
            raise ValueError(
                f"truncation='continue' resets a truncated lane to its own state, but {name} "
                "cannot be reset to a state with its state keys (see the collector's state_keys "
                "check). Use truncation='extend' (a StepCounter time limit), 'drop' or 'auto'."
            )
        return TruncationPlan("continue", False, (), True)
    return TruncationPlan("auto", False, counters, restorable)


@contextlib.contextmanager
def raised_time_limits(counters: tuple[StepCounter, ...], steps: int) -> Iterator[None]:
    """Within the block every counter's ``max_steps`` is at least ``steps``; restored after."""
    saved = [c.max_steps for c in counters]
    try:
        for c, m in zip(counters, saved):
            c.max_steps = max(int(m), int(steps))
        yield
    finally:
        for c, m in zip(counters, saved):
            c.max_steps = m
