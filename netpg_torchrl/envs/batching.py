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

#: How :func:`make_batched_env` stacks an unbatched env: ``SerialEnv``, ``ParallelEnv``, or
#: (PettingZoo ``ParallelEnv`` games only) one :class:`~netpg_torchrl.envs.PettingZooBatchedEnv`.
BATCHED_MODES = ("serial", "parallel", "adapter", "auto")

BatchedMode = Literal["serial", "parallel", "adapter", "auto"]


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
            "unbatched env in a SerialEnv (the default), 'parallel' in a ParallelEnv, 'adapter' "
            "(PettingZoo ParallelEnv games) steps the raw games in one PettingZooBatchedEnv, "
            "'auto' is 'adapter' for PettingZoo games and 'serial' otherwise."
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


def _is_pettingzoo_game(env) -> bool:
    try:
        from pettingzoo import ParallelEnv
    except ImportError:  # pragma: no cover - pettingzoo is a dependency
        return False
    return isinstance(env, ParallelEnv)


def _call_factory(
    env_fn: EnvFn, batch_shape: tuple[int, ...], seed: int, *, allow_game: bool = False
) -> EnvBase:
    try:
        params = inspect.signature(env_fn).parameters
    except (TypeError, ValueError):
        params = {}
    if "batch_size" in params:
        env = env_fn(batch_size=batch_shape, seed=seed)
    else:
        env = env_fn(n_envs=math.prod(batch_shape), seed=seed)
    if allow_game and _is_pettingzoo_game(env):
        return env
    if _is_pettingzoo_game(env):
        name = getattr(env_fn, "__name__", type(env_fn).__name__)
        raise TypeError(
            f"env_fn {name} returned the PettingZoo game {type(env).__name__} itself: pass "
            "batched='adapter' (which steps raw ParallelEnv games), or return "
            "PettingZooWrapper(game, seed=seed) from env_fn."
        )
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
    batched: BatchedMode = "serial",
) -> EnvBase:
    """An env with batch ``batch_shape`` from ``env_fn``.

    ``env_fn(batch_size=batch_shape, seed=...)`` if the factory takes ``batch_size``,
    else ``env_fn(n_envs=prod(batch_shape), seed=...)``. A flat ``[B]`` result is
    reshaped (``BatchSizeTransform``); an unbatched ``[]`` one is rebuilt ``B`` times
    with seeds ``seed, seed + 1, ...`` (``env_fn(n_envs=1, seed=seed + k)``) inside a
    ``SerialEnv`` (``batched="serial"``) or ``ParallelEnv`` (``"parallel"``).

    ``batched="adapter"`` is for PettingZoo ``ParallelEnv`` games: ``env_fn`` returns
    either a ``PettingZooWrapper(game, seed=seed)`` (the same factory as for
    ``"serial"``; the adapter takes the game out of each of the ``B`` wrappers,
    :meth:`~netpg_torchrl.envs.PettingZooBatchedEnv.from_wrappers`, and keeps the
    wrapper's group key and agent order) or the raw game (reset once with
    ``seed + k``, group ``"agents"``). The result is one
    :class:`~netpg_torchrl.envs.PettingZooBatchedEnv` of batch ``batch_shape`` (no
    reshape transform), whose observations, rewards and done flags equal the
    ``"serial"`` route's under the conditions its docstring states. Factories that
    return anything else, or an env that is batched already, are used as in the
    other modes when batched; an unbatched non-PettingZoo env raises.

    ``batched="auto"``: ``"adapter"`` when ``env_fn`` gives a PettingZoo game (raw or in
    a ``PettingZooWrapper``), ``"serial"`` for any other unbatched env (the drop-in
    builder's default: the adapter's trajectories equal the ``SerialEnv``'s, 6-8x
    faster, ``benchmarks/pettingzoo_route.py``).
    """
    check_env_fn(env_fn)
    _check_batched(batched)
    shape = tuple(check_batch_size(batch_shape, name="batch_shape"))
    total = math.prod(shape)
    env = _call_factory(env_fn, shape, seed, allow_game=batched in ("adapter", "auto"))
    if batched == "auto":
        from torchrl.envs import PettingZooWrapper

        pz = _is_pettingzoo_game(env) or isinstance(env, PettingZooWrapper)
        batched = "adapter" if pz else "serial"
    if batched == "adapter" and (_is_pettingzoo_game(env) or tuple(env.batch_size) == ()):
        return _make_adapter(env_fn, env, shape, seed)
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
        # auto_unwrap=False keeps a factory's own TransformedEnv whole, so its transforms
        # (e.g. a StepCounter) keep working on the flat [B] batch they were built on; merged
        # into one Compose with the reshape they would see [R, M, L] specs and [B] resets.
        return TransformedEnv(env, ReshapeBatch(shape), auto_unwrap=False)
    raise ValueError(
        f"env_fn returned an env with batch_size {bs}; expected [], [{total}] or {list(shape)} "
        f"(asked for n_envs={total})."
    )


def _make_adapter(env_fn: EnvFn, probe, shape: tuple[int, ...], seed: int) -> EnvBase:
    """``batched="adapter"``: one :class:`PettingZooBatchedEnv` over ``prod(shape)`` games."""
    from torchrl.envs import PettingZooWrapper

    from netpg_torchrl.envs.pettingzoo_batched import PettingZooBatchedEnv

    name = getattr(env_fn, "__name__", type(env_fn).__name__)
    is_game = _is_pettingzoo_game(probe)
    if not is_game and not isinstance(probe, PettingZooWrapper):
        probe.close()
        raise ValueError(
            f"batched='adapter' steps PettingZoo ParallelEnv games, but env_fn {name} returned "
            f"an unbatched {type(probe).__name__}: return PettingZooWrapper(game, seed=seed) or "
            "the game itself, or use batched='serial'."
        )
    probe.close()  # the sub-envs are rebuilt below, each with its own seed
    made = [_call_factory(env_fn, (1,), seed + k, allow_game=True) for k in range(math.prod(shape))]
    if is_game:
        if not all(_is_pettingzoo_game(m) for m in made):
            raise TypeError(f"env_fn {name} returned a mix of PettingZoo games and other envs.")
        out = PettingZooBatchedEnv(made, batch_size=shape, seed=seed)
    else:
        if not all(isinstance(m, PettingZooWrapper) for m in made):
            raise TypeError(f"env_fn {name} returned a mix of PettingZooWrappers and other envs.")
        out = PettingZooBatchedEnv.from_wrappers(made, batch_size=shape)
    out.env_fn_name = name  # for messages that name the user's env (choose_estimator)
    return out
