"""Batched TorchRL env of the multi-agent newsvendor game (seed paper, Section V).

The equations live in :mod:`netpg_torchrl.envs.newsvendor_math`; this module adds
specs, keys, validation, resets and batching around
:func:`~netpg_torchrl.envs.newsvendor_math.newsvendor_step`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import EnvBase
from torchrl.envs.utils import _update_during_reset

from netpg_torchrl.envs.batching import check_batch_size
from netpg_torchrl.envs.newsvendor_math import (
    check_device,
    newsvendor_step,
    validate_newsvendor_params,
)

__all__ = ["NewsvendorEnv", "validate_newsvendor_params"]

_ACTION_KEY = ("agents", "action")
_INT_DTYPES = (torch.int8, torch.int16, torch.int32, torch.int64, torch.uint8)


class NewsvendorEnv(EnvBase):
    """Multi-agent newsvendor game as a batched, stateless TorchRL env.

    ``N`` suppliers serve a market with demand ``D`` that opens once per time slot.
    At step ``t`` the market is in phase ``t mod N``; each agent picks the slot
    ``a_i in {0, ..., N-1}`` (modulo ``N``) at which it supplies. With
    ``m_t = sum_n 1[a_{n,t} = t mod N]`` matching agents, the inventories update by
    eq. ``eq_inv_dy``

    ``s_{i,t} = max(1[a_{i,t}=t mod N] D, s_{i,t-1}) - 1[a_{i,t}=t mod N] D / m_t``

    (a matching agent restocks to at least ``D`` and sells its share ``D/m_t``) and
    every agent receives the same reward

    ``r_t = -c_o/N |m_t D - D| - c_s/N sum_n s_{n,t}``.

    The inventory cost uses the **post-update** inventory ``s_{n,t}``: the reward
    equation and ``eq_inv_dy`` carry the same time index ``t`` and ``s_{i,t}`` is
    defined by ``eq_inv_dy`` as a function of ``a_{i,t}``, so the cost of carrying
    stock is charged on what is left after this step's sales. It is still a
    function ``r(s, a)`` of the pre-step state and the joint action, as the Markov
    game of Section II needs.

    All agents receive the identical reward, so this is a Markov potential game
    whose potential is the common reward itself. The Markov state is
    ``(s_{t-1}, t mod N)``: the joint inventory and the phase. The dynamics are
    deterministic; the only randomness is :meth:`rand_action`, which draws from
    the env's own :attr:`rng` (a ``torch.Generator`` made in :meth:`_set_seed`).

    The env is *stateless* (like :class:`~torchrl.envs.PendulumEnv`): the state
    travels in the tensordict (``"inventory"``, ``"phase"``, ``"step_count"``, also
    declared in ``state_spec``) and ``_step`` reads it from there.

    Key layout, with ``B`` the batch size and ``N = n_agents``:

    =============================  ================  =====  ==============================================
    key                            shape             dtype  meaning
    =============================  ================  =====  ==============================================
    ``("agents", "observation")``  ``[*B, N, 1+N]``  float  ``[s_i, one_hot(t mod N)]`` per agent
    ``("agents", "inventory")``    ``[*B, N, 1]``    float  own inventory ``s_i``
    ``"inventory"``                ``[*B, N]``       float  joint inventory ``s`` (Markov state)
    ``"phase"``                    ``[*B]``          int64  ``t mod N`` (Markov state), ``Categorical(N)``
    ``"step_count"``               ``[*B, 1]``       int64  steps since the last reset
    ``("agents", "action")``       ``[*B, N]``       int64  slot ``a_i``, ``Categorical(N)`` (not one-hot)
    ``("agents", "reward")``       ``[*B, N, 1]``    float  common reward, identical for all agents
    ``"done"``                     ``[*B, 1]``       bool   ``terminated | truncated``
    ``"terminated"``               ``[*B, 1]``       bool   always ``False`` (the game never ends)
    ``"truncated"``                ``[*B, 1]``       bool   ``step_count >= max_steps`` (if given)
    ``"_reset"``                   ``[*B, 1]``       bool   partial-reset mask (input of ``reset``)
    =============================  ================  =====  ==============================================

    Resets: ``reset()`` starts every copy at ``inventory = initial_inventory`` for
    all agents, phase ``0`` and ``step_count = 0``. ``reset(td, set_state=True)``
    with ``td["inventory"]`` ``[*B, N]`` and ``td["phase"]`` ``[*B]`` starts from that
    state (``step_count = 0``); without ``set_state=True`` a state in ``td`` is
    honoured with a ``FutureWarning`` in torchrl 0.14 and ignored from 0.15. A
    ``"_reset"`` mask resets only the masked copies; the others keep their state.
    Collectors' auto-resets do this with ``set_state=False`` (torchrl strips the
    state and merges the kept copies back); by hand, call
    ``env.reset(td, set_state=False)`` with ``td`` holding the mask and the
    current state.

    Args:
        n_agents: number of agents ``N >= 2``.
        demand: market demand ``D > 0``.
        opportunity_cost: ``c_o >= 0``.
        inventory_cost: ``c_s >= 0``.
        initial_inventory: every agent's inventory after a plain reset, ``>= 0``.
        max_steps: episode length for truncation, or ``None`` (never truncates).
        batch_size: batch of independent copies ``[*B]``.
        device: torch device (``"cpu"``, ``"cuda"``, ``"cuda:1"`` or ``"auto"``: CUDA when
            available). On the CPU, bad actions and reset states raise a ``ValueError``
            that names the key and the offending values. On any other device the same
            checks run as asynchronous device asserts (``torch._assert_async``, with the
            same message), so stepping and resetting make no host sync: a bad value then
            surfaces as a ``RuntimeError`` at a later synchronisation point.
        seed: seed of :attr:`rng`; ``None`` seeds it non-deterministically.
        dtype: float dtype of inventories, observations and rewards.
    """

    _supports_set_state = True
    state_keys = ("inventory", "phase")
    rng: torch.Generator | None = None

    def __init__(
        self,
        *,
        n_agents: int = 5,
        demand: float = 1.0,
        opportunity_cost: float = 0.3,
        inventory_cost: float = 0.1,
        initial_inventory: float = 1.0,
        max_steps: int | None = None,
        batch_size: Sequence[int] | torch.Size | int = (),
        device: torch.device | str = "cpu",
        seed: int | None = None,
        dtype: torch.dtype = torch.float32,
    ) -> None:
        validate_newsvendor_params(
            n_agents=n_agents,
            demand=demand,
            opportunity_cost=opportunity_cost,
            inventory_cost=inventory_cost,
            initial_inventory=initial_inventory,
            max_steps=max_steps,
        )
        if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
            raise ValueError(f"dtype must be a floating torch.dtype, got dtype={dtype!r}.")
        batch_size = check_batch_size(batch_size)
        device = check_device(device)
        super().__init__(device=device, batch_size=batch_size)
        self._sync_checks = device.type == "cpu"
        self.n_agents = int(n_agents)
        self.demand = float(demand)
        self.opportunity_cost = float(opportunity_cost)
        self.inventory_cost = float(inventory_cost)
        self.initial_inventory = float(initial_inventory)
        self.max_steps = None if max_steps is None else int(max_steps)
        self.dtype = dtype
        self._agents_batch = torch.Size((*self.batch_size, self.n_agents))
        self._make_spec()
        self.set_seed(seed)

    # ------------------------------------------------------------------ specs
    def _make_spec(self) -> None:
        B, N, dev, dt = self.batch_size, self.n_agents, self.device, self.dtype
        self.observation_spec = Composite(
            agents=Composite(
                observation=Unbounded(shape=(*B, N, 1 + N), dtype=dt, device=dev),
                inventory=Unbounded(shape=(*B, N, 1), dtype=dt, device=dev),
                shape=(*B, N),
                device=dev,
            ),
            inventory=Unbounded(shape=(*B, N), dtype=dt, device=dev),
            phase=Categorical(n=N, shape=B, dtype=torch.int64, device=dev),
            step_count=Unbounded(shape=(*B, 1), dtype=torch.int64, device=dev),
            shape=B,
            device=dev,
        )
        # Stateless env: the previous output is the next input. Declaring the state
        # in state_spec makes batched/parallel wrappers forward it to _step.
        self.state_spec = Composite(
            inventory=Unbounded(shape=(*B, N), dtype=dt, device=dev),
            phase=Categorical(n=N, shape=B, dtype=torch.int64, device=dev),
            step_count=Unbounded(shape=(*B, 1), dtype=torch.int64, device=dev),
            shape=B,
            device=dev,
        )
        self.action_spec = Composite(
            agents=Composite(
                action=Categorical(n=N, shape=(*B, N), dtype=torch.int64, device=dev),
                shape=(*B, N),
                device=dev,
            ),
            shape=B,
            device=dev,
        )
        self.reward_spec = Composite(
            agents=Composite(
                reward=Unbounded(shape=(*B, N, 1), dtype=dt, device=dev),
                shape=(*B, N),
                device=dev,
            ),
            shape=B,
            device=dev,
        )
        self.done_spec = Composite(
            done=Categorical(n=2, shape=(*B, 1), dtype=torch.bool, device=dev),
            terminated=Categorical(n=2, shape=(*B, 1), dtype=torch.bool, device=dev),
            truncated=Categorical(n=2, shape=(*B, 1), dtype=torch.bool, device=dev),
            shape=B,
            device=dev,
        )

    # ------------------------------------------------------------------- seed
    def _set_seed(self, seed: int | None) -> None:
        rng = torch.Generator(device=self.device)
        if seed is None:
            rng.seed()
        else:
            rng.manual_seed(int(seed))
        self.rng = rng

    def to(self, device) -> NewsvendorEnv:
        """Move the env (specs, :attr:`rng`, checks) to ``device``.

        A generator cannot move between device types, so :attr:`rng` is rebuilt on the
        new device from its initial seed (``rng.initial_seed()``): the random-action
        stream restarts there. Collectors call this when their ``env_device`` differs.
        """
        device = check_device(device)
        if device == self.device:
            return self
        out = super().to(device)
        self._sync_checks = device.type == "cpu"
        if self.rng is not None and self.rng.device != device:
            self.rng = torch.Generator(device=device).manual_seed(self.rng.initial_seed())
        return out

    def rand_action(self, tensordict: TensorDictBase | None = None) -> TensorDictBase:
        """Uniform random joint action drawn from :attr:`rng` (not the global RNG).

        ``env.rollout(policy=None)`` uses this, so ``env.set_seed(s)`` alone makes
        random rollouts reproducible.
        """
        action = torch.randint(
            0,
            self.n_agents,
            (*self.batch_size, self.n_agents),
            generator=self.rng,
            device=self.device,
        )
        out = self.full_action_spec.zero()
        out.set(_ACTION_KEY, action)
        if tensordict is None:
            return out
        return tensordict.update(out)

    # ---------------------------------------------------------------- helpers
    def _in_range(self, x: torch.Tensor, low: float, high: float) -> bool:
        """``True`` when every entry of ``x`` is in ``[low, high)`` (``NaN`` is not), read with
        one ``aminmax`` on the CPU: the fast path of the checks. ``False`` off the CPU or
        for an empty ``x``; then the :meth:`_require` checks run and name the bad values."""
        if not self._sync_checks or x.numel() == 0:
            return False
        lo, hi = torch.aminmax(x)
        return lo.item() >= low and hi.item() < high

    def _require(self, ok: torch.Tensor, message) -> None:
        """Raise ``ValueError(message())`` unless ``ok`` (a bool tensor) is all true.

        On the CPU this reads ``ok`` (and builds the message, which may read the bad
        values); elsewhere it is an asynchronous device assert with a fixed message, so
        that the hot loop does not sync with the host.
        """
        if self._sync_checks:
            if not bool(ok.all()):
                raise ValueError(message())
        else:
            torch._assert_async(ok.all(), message(detail=False))

    def _observe(
        self, inventory: torch.Tensor, phase: torch.Tensor, step_count: torch.Tensor
    ) -> TensorDict:
        """Observation entries (root and group) from the state.

        ``("agents", "observation")`` is ``[s_i, one_hot(t mod N)]``: the one-hot rows come
        from a table indexed by the phase (:meth:`_phase_rows`) and the inventory is written
        into column 0, the same values as ``cat([s, one_hot(phase)])`` in two kernels. The
        TensorDicts are built without per-entry validation (``_new_unsafe``): every entry is
        made here with the declared shape, dtype and device.
        """
        B, N = self.batch_size, self.n_agents
        observation = self._phase_rows().index_select(0, phase.reshape(-1)).view(*B, N, 1 + N)
        observation[..., 0] = inventory
        own = inventory.unsqueeze(-1)  # [*B, N, 1]
        agents = TensorDict._new_unsafe(
            {"observation": observation, "inventory": own},
            batch_size=self._agents_batch,
            device=self.device,
        )
        return TensorDict._new_unsafe(
            {"agents": agents, "inventory": inventory, "phase": phase, "step_count": step_count},
            batch_size=B,
            device=self.device,
        )

    def _phase_rows(self) -> torch.Tensor:
        """``[N, N, 1 + N]``: row ``p`` is every agent's observation at phase ``p`` with ``s = 0``."""
        rows = self.__dict__.get("_phase_rows_cache")
        if rows is None or rows.device != self.device:
            N = self.n_agents
            onehot = torch.eye(N, dtype=self.dtype, device=self.device)
            rows = torch.cat([onehot.new_zeros(N, 1), onehot], -1)
            rows = rows.unsqueeze(-2).expand(N, N, 1 + N).contiguous()
            self.__dict__["_phase_rows_cache"] = rows
        return rows

    def _initial_state(self) -> tuple[torch.Tensor, torch.Tensor]:
        B, N = self.batch_size, self.n_agents
        inventory = torch.full(
            (*B, N), self.initial_inventory, dtype=self.dtype, device=self.device
        )
        phase = torch.zeros(B, dtype=torch.int64, device=self.device)
        return inventory, phase

    def _read_state(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """Validated ``(inventory, phase)`` from a reset-to-state tensordict."""
        B, N = self.batch_size, self.n_agents
        missing = [k for k in self.state_keys if k not in tensordict.keys()]
        if missing:
            raise ValueError(
                f"reset(..., set_state=True) needs the state keys {list(self.state_keys)} "
                f"in the tensordict, missing {missing}: pass 'inventory' of shape "
                f"{[*B, N]} and 'phase' of shape {list(B)}, or call reset() without "
                f"set_state=True to start from the initial state."
            )
        inventory = torch.as_tensor(tensordict.get("inventory"), device=self.device)
        phase = torch.as_tensor(tensordict.get("phase"), device=self.device)
        if inventory.shape != torch.Size((*B, N)):
            raise ValueError(
                f"state key 'inventory' must have shape {[*B, N]} (batch_size + "
                f"[n_agents]), got {list(inventory.shape)}."
            )
        if phase.shape != B:
            raise ValueError(
                f"state key 'phase' must have shape {list(B)} (the batch_size, no "
                f"trailing singleton), got {list(phase.shape)}."
            )
        if not inventory.is_floating_point() and inventory.dtype not in _INT_DTYPES:
            raise ValueError(
                f"state key 'inventory' must be a real tensor, got dtype {inventory.dtype}."
            )
        if phase.is_floating_point() or phase.dtype not in _INT_DTYPES:
            raise ValueError(
                f"state key 'phase' must be an integer tensor, got dtype {phase.dtype}."
            )
        inventory = inventory.to(self.dtype)
        if self._in_range(inventory, 0, math.inf) and self._in_range(phase, 0, N):
            return inventory, phase.to(torch.int64)
        self._require(
            torch.isfinite(inventory),
            lambda detail=True: "state key 'inventory' must be finite, got NaN or inf entries.",
        )
        self._require(
            inventory >= 0,
            lambda detail=True: (
                "state key 'inventory' must be >= 0, got "
                + (f"a minimum of {inventory.min().item()}." if detail else "a negative entry.")
            ),
        )
        self._require(
            (phase >= 0) & (phase < N),
            lambda detail=True: (
                f"state key 'phase' must be in {{0, ..., {N - 1}}} (t mod "
                "n_agents), got "
                + (
                    f"values in [{phase.min().item()}, {phase.max().item()}]."
                    if detail
                    else "a value outside that range."
                )
            ),
        )
        return inventory, phase.to(torch.int64)

    # ------------------------------------------------------------------ reset
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        set_state = bool(kwargs.get("set_state", False))
        B = self.batch_size
        if set_state:
            if tensordict is None:
                raise ValueError(
                    "reset(set_state=True) needs a tensordict carrying 'inventory' and "
                    "'phase'; pass one, or call reset() without set_state=True."
                )
            inventory, phase = self._read_state(tensordict)
        else:
            inventory, phase = self._initial_state()
        step_count = torch.zeros((*B, 1), dtype=torch.int64, device=self.device)

        reset_mask = None if tensordict is None else tensordict.get("_reset", None)
        # off the CPU the merge below runs even for a full mask (same values, no sync)
        partial = reset_mask is not None and (not self._sync_checks or not bool(reset_mask.all()))
        if partial:
            # Partial reset: copies outside the mask keep the state they carry.
            # (When only "_reset" is passed, as in collectors' auto-resets, the
            # state is absent here and EnvBase.reset merges the kept entries back
            # from the input tensordict.)
            # With set_state=True the state read above may be the very tensor the copies
            # outside the mask keep (same dtype): then torch.where would return its values
            # unchanged, and the tensor itself is kept (the merge after _reset skips it too).
            mask = reset_mask.reshape(B)
            old_inv = tensordict.get("inventory", None)
            if old_inv is not None and old_inv is not inventory:
                inventory = torch.where(mask.unsqueeze(-1), inventory, old_inv.to(self.dtype))
            old_phase = tensordict.get("phase", None)
            if old_phase is not None and old_phase is not phase:
                phase = torch.where(mask, phase, old_phase.to(torch.int64))
            old_count = tensordict.get("step_count", None)
            if old_count is not None:
                step_count = torch.where(mask.unsqueeze(-1), step_count, old_count.to(torch.int64))

        out = self._observe(inventory, phase, step_count)
        leaves = out._tensordict  # declared shapes and dtypes, set without validation
        for key in ("done", "terminated", "truncated"):
            leaves[key] = torch.zeros((*B, 1), dtype=torch.bool, device=self.device)
        return out

    # ------------------------------------------------------- TorchRL's processing
    # ``EnvBase.step`` / ``reset`` complete missing done keys from the specs and check the
    # done flags after a reset (``_complete_done``, ``_reset_check_done``): both are no-ops
    # for this env, whose ``_step`` and ``_reset`` always write every done key with its
    # spec's shape (all ``False`` after a reset), and together they cost about as much as
    # the step's own arithmetic. The merge of a partial reset into the input
    # (``_update_during_reset``: reset lanes take the reset's entries, the others keep
    # theirs, entries on one side only are padded with 0) is done leaf by leaf with one
    # ``torch.where`` each (:func:`_merge_partial_reset`). With ``run_type_checks=True``,
    # or an input that is not a plain TensorDict of tensors, TorchRL's own code runs.
    def _step_proc_data(self, next_tensordict_out: TensorDictBase) -> TensorDictBase:
        if self.run_type_checks:
            return super()._step_proc_data(next_tensordict_out)
        return next_tensordict_out

    def _reset_proc_data(self, tensordict, tensordict_reset):
        if self.run_type_checks or tensordict is None:
            return super()._reset_proc_data(tensordict, tensordict_reset)
        merged = _merge_partial_reset(tensordict, tensordict_reset, self.batch_size)
        if merged is None:
            return _update_during_reset(tensordict_reset, tensordict, self.reset_keys)
        return merged

    # ------------------------------------------------------------------- step
    def _check_action(self, action: torch.Tensor) -> torch.Tensor:
        B, N = self.batch_size, self.n_agents
        expected = torch.Size((*B, N))
        if action.shape != expected:
            hint = (
                " (looks one-hot: this env takes categorical actions, use argmax(-1))"
                if action.shape == torch.Size((*B, N, N))
                else ""
            )
            raise ValueError(
                f"{_ACTION_KEY} must have shape {list(expected)} (batch_size + "
                f"[n_agents]), got {list(action.shape)}{hint}."
            )
        if action.is_floating_point() or action.dtype not in _INT_DTYPES:
            raise ValueError(
                f"{_ACTION_KEY} must be an integer tensor (int64 slot indices) of shape "
                f"{list(expected)}, got dtype {action.dtype}."
            )
        if self._in_range(action, 0, N):
            return action.to(torch.int64)
        self._require(
            (action >= 0) & (action < N),
            lambda detail=True: (
                f"{_ACTION_KEY} entries must be in {{0, ..., {N - 1}}}, got "
                + (
                    f"values in [{action.min().item()}, {action.max().item()}]."
                    if detail
                    else "a value outside that range."
                )
            ),
        )
        return action.to(torch.int64)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        B, N = self.batch_size, self.n_agents
        action = tensordict.get(_ACTION_KEY, None)
        if action is None:
            raise ValueError(
                f"step() needs the action {_ACTION_KEY} of shape {[*B, N]} in the tensordict."
            )
        action = self._check_action(action)
        inventory = tensordict.get("inventory", None)
        phase = tensordict.get("phase", None)
        step_count = tensordict.get("step_count", None)
        if inventory is None or phase is None or step_count is None:
            missing = [k for k in (*self.state_keys, "step_count") if k not in tensordict.keys()]
            raise ValueError(
                f"step() needs the state {missing} in the tensordict (this env is "
                f"stateless): step from the output of reset() or of a previous step."
            )
        step_count = step_count + 1

        reward, next_inventory, next_phase = newsvendor_step(
            inventory,
            phase,
            action,
            demand=self.demand,
            opportunity_cost=self.opportunity_cost,
            inventory_cost=self.inventory_cost,
        )
        out = self._observe(next_inventory, next_phase, step_count)
        out.get("agents")._tensordict["reward"] = (
            reward[..., None, None].expand(*B, N, 1).contiguous()
        )
        terminated = torch.zeros((*B, 1), dtype=torch.bool, device=self.device)
        if self.max_steps is None:
            truncated = torch.zeros_like(terminated)
            done = torch.zeros_like(terminated)
        else:
            truncated = step_count >= self.max_steps
            done = terminated | truncated
        # entries of the declared shapes and dtypes, set without validation (_new_unsafe)
        leaves = out._tensordict
        leaves["terminated"], leaves["truncated"], leaves["done"] = terminated, truncated, done
        return out


def _merge_partial_reset(
    tensordict: TensorDictBase, tensordict_reset: TensorDictBase, batch_size: torch.Size
) -> TensorDictBase | None:
    """TorchRL's ``_update_during_reset`` for a root ``"_reset"`` mask, leaf by leaf.

    The same values as ``tensordict.where(~reset, tensordict_reset, pad=0)`` written
    into ``tensordict`` (new tensors set under its keys, none written in place), with
    ``"_reset"`` popped. ``None`` (the caller runs TorchRL's) unless both are plain,
    unlocked ``TensorDict`` trees of tensors with the same nested TensorDicts.

    The walk reads and writes the TensorDicts' own key -> value dicts: every value set
    is a ``torch.where`` of two entries of the declared shape (or of one entry and a
    zero), so it has that entry's shape, dtype and device and TensorDict's per-entry
    validation would change nothing (about 3x faster for the newsvendor's 8 leaves).
    """
    if not _plain_tree(tensordict) or not _plain_tree(tensordict_reset):
        return None
    reset = tensordict.get("_reset", None)
    if reset is None or bool(reset.all()):
        new = tensordict_reset.exclude("_reset")
        tensordict.pop("_reset", None)
        return tensordict.update(new, update_batch_size=True)
    pairs: list = []
    created: list = []
    if not _pair_leaves(tensordict, tensordict_reset, pairs, created):
        return None
    for out, key, sub in created:  # nested TensorDicts only the reset has
        out[key] = sub
    mask = reset.reshape(batch_size)
    conds: dict[int, torch.Tensor] = {}
    zeros: dict = {}
    del tensordict._tensordict["_reset"]
    for out, key, old_v, new_v in pairs:
        ref = new_v if new_v is not None else old_v
        cond = conds.get(ref.ndim)
        if cond is None:
            cond = conds[ref.ndim] = mask.view(*mask.shape, *([1] * (ref.ndim - mask.ndim)))
        if old_v is None or new_v is None:
            zero = zeros.get(ref.dtype)
            if zero is None:
                zero = zeros[ref.dtype] = torch.tensor(0, dtype=ref.dtype, device=ref.device)
            value = (
                torch.where(cond, new_v, zero) if old_v is None else torch.where(cond, zero, old_v)
            )
        elif new_v is old_v:  # where(cond, x, x) is x (the state a set_state reset kept)
            continue
        else:
            value = torch.where(cond, new_v, old_v)
        out[key] = value
    return tensordict


def _plain_tree(td: TensorDictBase) -> bool:
    """Whether ``td`` and every TensorDict nested in it are plain, unlocked ``TensorDict``s."""
    if type(td) is not TensorDict or td.is_locked:
        return False
    return all(_plain_tree(v) for v in td._tensordict.values() if not isinstance(v, torch.Tensor))


def _pair_leaves(old: TensorDict, new: TensorDict, pairs: list, created: list) -> bool:
    """Appends ``(old's dict, key, old leaf or None, new leaf or None)`` to ``pairs`` for
    every leaf of ``old`` and ``new`` except ``"_reset"``, and to ``created`` the nested
    TensorDicts only ``new`` has (``(old's dict, key, empty TensorDict)``, for the caller to
    insert). ``False``, with nothing written, where a key holds a tensor on one side and a
    TensorDict on the other."""
    out, src = old._tensordict, new._tensordict
    for key in out.keys() | src.keys():
        if key == "_reset":
            continue
        a, b = out.get(key), src.get(key)
        a_leaf = a is None or isinstance(a, torch.Tensor)
        b_leaf = b is None or isinstance(b, torch.Tensor)
        if a_leaf and b_leaf:
            pairs.append((out, key, a, b))
            continue
        if a is None:  # a TensorDict only the reset has
            a = TensorDict._new_unsafe({}, batch_size=b.batch_size, device=b.device)
            created.append((out, key, a))
        elif a_leaf or not (b is None or isinstance(b, TensorDict)):
            return False
        if not _pair_leaves(a, _EMPTY if b is None else b, pairs, created):
            return False
    return True


_EMPTY = TensorDict._new_unsafe({}, batch_size=torch.Size([]))
