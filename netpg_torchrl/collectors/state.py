"""Which keys restore an env's state, and whether ``reset(td, set_state=True)`` gets them.

The collector restarts value lanes at ``s_T1`` / ``s_{T1+1}`` and (``truncation=
"continue"``) truncated lanes at their own state with ``env.reset(td,
set_state=True)``. Two TorchRL facts (torchrl 0.14.1, ``envs/transforms/_base.py``)
make that silently wrong through a ``TransformedEnv``:

* ``TransformedEnv.state_keys`` is ``EnvBase``'s property, the keys of the
  *transformed* env's ``state_spec`` (e.g. only ``"step_count"`` under a
  ``StepCounter``), not the base env's ``state_keys`` attribute;
* ``TransformedEnv._reset`` passes the base env only ``reset_keys`` and the
  ``state_spec`` keys: a state held in the observation spec (as
  :class:`~netpg_torchrl.envs.finite_game.FiniteMarkovPotentialGame`'s ``"state"``)
  is dropped and the base env resets to its initial state.

:func:`resolve_state_keys` takes the keys from the innermost base env and refuses
keys a transform would drop.
"""

from __future__ import annotations

from tensordict.utils import NestedKey
from torchrl.envs import EnvBase, TransformedEnv

__all__ = ["resolve_state_keys"]


def _innermost(env: EnvBase) -> EnvBase:
    while isinstance(env, TransformedEnv):
        env = env.base_env
    return env


def resolve_state_keys(
    env: EnvBase, state_keys: tuple[NestedKey, ...] | None = None
) -> tuple[tuple[NestedKey, ...], str | None]:
    """``(keys, problem)``: the state keys, and ``None`` or why reset-to-state fails.

    ``problem`` names the env and says how to fix it; ``keys`` may be empty when the
    env does not say which keys hold its state.
    """
    name = type(env).__name__
    if not getattr(env, "_supports_set_state", False):
        return (), (f"{name} cannot be reset to a state (_supports_set_state is False)")
    base = _innermost(env)
    keys = tuple(state_keys or getattr(base, "state_keys", None) or ())
    if not keys:
        return (), (
            f"{name} does not say which keys hold its state: pass state_keys=... or give the "
            "env a `state_keys` attribute"
        )
    if isinstance(env, TransformedEnv):
        forwarded = set(env.state_spec.keys(True, True))
        dropped = [k for k in keys if k not in forwarded]
        if dropped:
            return keys, (
                f"{name} does not forward the state keys {dropped} of {type(base).__name__} on "
                "reset (a TransformedEnv passes the base env only its state_spec keys): declare "
                f"them in {type(base).__name__}.state_spec, or avoid value rollouts "
                "(estimator='q')"
            )
    return keys, None
