"""Batched TorchRL envs from a user's factory: ``[R, (M,) L]`` batches, reset-to-state checks."""

from __future__ import annotations

import inspect
import math
import numbers
from collections.abc import Callable, Sequence
from typing import Literal

import torch
from torchrl.envs import BatchSizeTransform, EnvBase, ParallelEnv, SerialEnv, TransformedEnv

__all__ = [
    "BATCHED_MODES",
    "EnvFn",
    "ReshapeBatch",
    "check_batch_size",
    "check_env_fn",
    "make_batched_env",
    "supports_reset_to_state",
]

#: An env factory ``env_fn(n_envs=..., seed=...)`` (or ``env_fn(batch_size=..., seed=...)``).
EnvFn = Callable[..., EnvBase]

#: How :func:`make_batched_env` stacks an unbatched env.
BATCHED_MODES = ("serial", "parallel")


def check_batch_size(
    batch_size: Sequence[int] | torch.Size | int, *, name: str = "batch_size"
) -> torch.Size:
    """``batch_size`` as a ``torch.Size`` of positive ints, or a ``ValueError`` naming it.

    An int ``B`` means ``[B]``; ``()`` is an unbatched env.
    """
    dims = (batch_size,) if isinstance(batch_size, numbers.Integral) else batch_size
    try:
        dims = tuple(dims)
    except TypeError:
        dims = None
    bad = dims is None or any(
        isinstance(d, bool) or not isinstance(d, numbers.Integral) or d < 1 for d in dims
    )
    if bad:
        raise ValueError(
            f"{name} must be a sequence of positive ints (the batch dims, e.g. {name}=[8] or "
            f"[4, 2]; () for an unbatched env), got {name}={batch_size!r}."
        )
    return torch.Size(int(d) for d in dims)


def check_env_fn(env_fn: EnvFn) -> None:
    """Raise a ``TypeError`` unless ``env_fn`` can be called as :func:`make_batched_env` calls it.

    That is ``env_fn(batch_size=..., seed=...)`` or ``env_fn(n_envs=..., seed=...)``
    (``**kwargs`` accepts both). Callables without an inspectable signature pass.
    """
    if isinstance(env_fn, EnvBase) or not callable(env_fn):
        raise TypeError(
            f"env_fn must be a callable env_fn(n_envs=..., seed=...) -> EnvBase, got "
            f"{type(env_fn).__name__}; pass the factory itself, not an env it built."
        )
    try:
        params = inspect.signature(env_fn).parameters
    except (TypeError, ValueError):  # builtins and some C callables: cannot tell
        return
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values()):
        return
    by_keyword = {
        n
        for n, p in params.items()
        if p.kind in (inspect.Parameter.POSITIONAL_OR_KEYWORD, inspect.Parameter.KEYWORD_ONLY)
    }
    if "seed" not in by_keyword or not by_keyword & {"n_envs", "batch_size"}:
        name = getattr(env_fn, "__name__", type(env_fn).__name__)
        raise TypeError(
            f"env_fn {name}{inspect.signature(env_fn)} must accept the keyword arguments "
            "n_envs= (or batch_size=) and seed=: it is called as env_fn(n_envs=B, seed=s) or "
            "env_fn(batch_size=shape, seed=s). Define it as `def env_fn(*, n_envs, seed): ...`."
        )


def _check_batched(batched: str) -> None:
    if batched not in BATCHED_MODES:
        raise ValueError(
            f"batched={batched!r} must be one of {list(BATCHED_MODES)}: 'serial' stacks an "
            "unbatched env in a SerialEnv (the default), 'parallel' in a ParallelEnv."
        )


def supports_reset_to_state(env: EnvBase) -> bool:
    """Whether ``env.reset(td, set_state=True)`` restores a saved state named by ``env.state_keys``."""
    return bool(getattr(env, "_supports_set_state", False)) and bool(
        getattr(env, "state_keys", None)
    )


class ReshapeBatch(BatchSizeTransform):
    """``BatchSizeTransform`` that also reshapes the input of (partial) resets.

    The stock transform reshapes outputs and step inputs only, so a partial reset's
    ``"_reset"`` mask would reach the base env with the new shape; setting
    ``enable_inv_on_reset`` runs its inverse (a reshape to the base batch) on resets too.
    """

    enable_inv_on_reset = True

    def __init__(self, batch_shape: tuple[int, ...]):
        super().__init__(reshape_fn=_Reshape(batch_shape))


class _Reshape:
    """``BatchSizeTransform`` reshape function (a class, so that it pickles)."""

    def __init__(self, shape: tuple[int, ...]):
        self.shape = tuple(shape)

    def __call__(self, data):
        return data.reshape(*self.shape)

    def __repr__(self) -> str:
        return f"reshape{self.shape}"


def _call_factory(env_fn: EnvFn, batch_shape: tuple[int, ...], seed: int) -> EnvBase:
    try:
        params = inspect.signature(env_fn).parameters
    except (TypeError, ValueError):
        params = {}
    if "batch_size" in params:
        env = env_fn(batch_size=batch_shape, seed=seed)
    else:
        env = env_fn(n_envs=math.prod(batch_shape), seed=seed)
    if not isinstance(env, EnvBase):
        name = getattr(env_fn, "__name__", type(env_fn).__name__)
        raise TypeError(
            f"env_fn {name} returned {type(env).__name__}, not a TorchRL EnvBase: it must "
            "return the env it builds (a missing `return`?), e.g. VmasEnv(...) or "
            "PettingZooWrapper(...)."
        )
    return env


def make_batched_env(
    env_fn: EnvFn,
    batch_shape: tuple[int, ...],
    *,
    seed: int = 0,
    batched: Literal["serial", "parallel"] = "serial",
) -> EnvBase:
    """An env with batch ``batch_shape`` from ``env_fn``.

    ``env_fn(batch_size=batch_shape, seed=...)`` if the factory takes ``batch_size``,
    else ``env_fn(n_envs=prod(batch_shape), seed=...)``. A flat ``[B]`` result is
    reshaped (``BatchSizeTransform``); an unbatched ``[]`` one is rebuilt ``B`` times
    with seeds ``seed, seed + 1, ...`` inside a ``SerialEnv`` (or ``ParallelEnv``).
    """
    check_env_fn(env_fn)
    _check_batched(batched)
    shape = tuple(check_batch_size(batch_shape, name="batch_shape"))
    total = math.prod(shape)
    env = _call_factory(env_fn, shape, seed)
    bs = tuple(env.batch_size)
    if bs == shape:
        return env
    if bs == ():
        env.close()
        cls = SerialEnv if batched == "serial" else ParallelEnv
        kwargs = [{"n_envs": 1, "seed": seed + k} for k in range(total)]
        env = cls(total, env_fn, create_env_kwargs=kwargs)
        bs = (total,)
    if bs == (total,):
        if len(shape) == 1:
            return env
        return TransformedEnv(env, ReshapeBatch(shape))
    raise ValueError(
        f"env_fn returned an env with batch_size {bs}; expected [], [{total}] or {list(shape)} "
        f"(asked for n_envs={total})."
    )
