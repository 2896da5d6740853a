"""Batched TorchRL envs from a user's factory: ``[R, (M,) L]`` batches, reset-to-state checks."""

from __future__ import annotations

import inspect
import math
from collections.abc import Callable
from typing import Literal

from torchrl.envs import BatchSizeTransform, EnvBase, ParallelEnv, SerialEnv, TransformedEnv

__all__ = ["EnvFn", "ReshapeBatch", "make_batched_env", "supports_reset_to_state"]

#: An env factory ``env_fn(n_envs=..., seed=...)`` (or ``env_fn(batch_size=..., seed=...)``).
EnvFn = Callable[..., EnvBase]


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
    params = inspect.signature(env_fn).parameters
    if "batch_size" in params:
        return env_fn(batch_size=batch_shape, seed=seed)
    return env_fn(n_envs=math.prod(batch_shape), seed=seed)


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
    shape = tuple(int(s) for s in batch_shape)
    total = math.prod(shape)
    env = _call_factory(env_fn, shape, seed)
    bs = tuple(env.batch_size)
    if bs == shape:
        return env
    if bs == ():
        env.close()
        if batched not in ("serial", "parallel"):
            raise ValueError(f"batched={batched!r} must be 'serial' or 'parallel'.")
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
