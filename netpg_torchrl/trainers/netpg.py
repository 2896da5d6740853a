"""The training loop of networked policy gradient play (Algorithm ``alg_DFP``)."""

from __future__ import annotations

import copy
from collections.abc import Callable, Mapping
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase

from netpg_torchrl.functional.metrics import METRICS, mean_holder_norm
from netpg_torchrl.modules.beliefs import _diag
from netpg_torchrl.objectives.schedules import PolynomialDecay
from netpg_torchrl.transforms.belief_error import belief_error

__all__ = ["METRICS", "NetPGTrainer", "holder_gradient_norm", "holder_gradient_sq_norm"]


def holder_gradient_sq_norm(copies: TensorDictBase) -> torch.Tensor:
    """``||grad of theta_i||^2`` for each holder, from the ``.grad`` of the copies' diagonal: ``[*R, N]``."""
    total = None
    nb = copies.batch_dims
    for leaf in copies.values(include_nested=True, leaves_only=True):
        if leaf.grad is None:
            continue
        d = _diag(leaf.grad, nb)  # [*R, N, *P]
        sq = d.pow(2).reshape(*d.shape[: nb - 1], -1).sum(-1)
        total = sq if total is None else total + sq
    if total is None:
        raise RuntimeError("no gradient on the parameter copies: call loss.backward() first.")
    return total


def holder_gradient_norm(copies: TensorDictBase) -> torch.Tensor:
    """``||grad of theta_i||`` for each holder: ``[*R, N]``."""
    return holder_gradient_sq_norm(copies).sqrt()


def _module_state(module) -> dict[str, Any] | None:
    """State of a stateful collector ``postproc`` (e.g. a learned baseline and its optimizer)."""
    if not isinstance(module, torch.nn.Module):
        return None
    out = {"module": {k: v.detach().clone() for k, v in module.state_dict().items()}}
    opt = getattr(module, "optimizer", None)
    if isinstance(opt, torch.optim.Optimizer):
        out["optimizer"] = copy.deepcopy(opt.state_dict())
    return out


def _load_module_state(module, state: Mapping[str, Any] | None) -> None:
    if state is None or not isinstance(module, torch.nn.Module):
        if (state is None) != (not isinstance(module, torch.nn.Module)):
            raise ValueError(
                "trainer state and trainer disagree on the collector's postproc module."
            )
        return
    module.load_state_dict(state["module"])
    opt = getattr(module, "optimizer", None)
    if "optimizer" in state and isinstance(opt, torch.optim.Optimizer):
        opt.load_state_dict(state["optimizer"])


class NetPGTrainer:
    """collect -> loss -> step -> consensus, vectorised over replications.

    One :meth:`step` is one iteration ``t`` of Algorithm ``alg_DFP``: every agent
    estimates its gradient with the two-horizon collector (acting and scoring with
    its own beliefs), takes the step ``theta_i <- theta_i + alpha_t hat(nabla)_i u_i``
    (eq. ``eq_pg``; implemented as SGD on ``loss_netpg = -surrogate``), then the
    copies are mixed by consensus (eq. ``eq_local_update``) over ``G_t``.

    Args:
        collector: a :class:`~netpg_torchrl.collectors.TwoHorizonCollector`.
        loss: a :class:`~netpg_torchrl.objectives.NetPGLoss` on the same policy.
        consensus: a :class:`~netpg_torchrl.transforms.ConsensusTransform`, or ``None``
            for independent learners that keep no beliefs.
        alpha0: initial step size ``alpha_0 > 0``.
        beta: decay exponent (``alpha_t = alpha_0 / t^beta``, Assumption ``as_step``).
        guard: optional hook ``guard(trainer, metrics)`` called at the end of every
            :meth:`step`, after consensus (the copies still hold this iteration's
            ``.grad``); e.g. :class:`~netpg_torchrl.runs.guards.FiniteGuard`,
            which raises on NaN/inf. Also settable as the attribute ``guard``.
    """

    def __init__(
        self,
        *,
        collector,
        loss: torch.nn.Module,
        consensus=None,
        alpha0: float,
        beta: float = 0.5,
        guard: Callable[[NetPGTrainer, TensorDict], None] | None = None,
    ):
        if not alpha0 > 0:
            raise ValueError(f"alpha0={alpha0} must be positive.")
        self.collector = collector
        self.loss = loss
        self.consensus = consensus
        self.copies = loss.policy.copies
        self.optimizer = torch.optim.SGD(self.copies.parameters(), lr=float(alpha0))
        self.scheduler = PolynomialDecay(self.optimizer, beta=beta)
        self.iteration = 0
        self.guard = guard

    @property
    def policy(self):
        return self.loss.policy

    def generators(self) -> dict[str, torch.Generator]:
        """The random streams that still run after construction, by name.

        ``policy`` (actions), ``collector`` (horizons ``T1``, ``T2``), ``env`` (its
        ``rng``) and ``graph`` (random topologies); absent ones are left out.
        """
        found = {
            "policy": getattr(self.policy, "generator", None),
            "collector": getattr(self.collector, "generator", None),
            "env": getattr(getattr(self.collector, "env", None), "rng", None),
            "graph": getattr(getattr(self.consensus, "graph", None), "generator", None),
        }
        return {k: g for k, g in found.items() if isinstance(g, torch.Generator)}

    def state_dict(self) -> dict[str, Any]:
        """Everything :meth:`step` depends on, as plain tensors and numbers.

        The parameter copies (true parameters and beliefs), optimizer and scheduler
        state, the iteration count (which is also the consensus step), the
        consensus buffers, the states of all :meth:`generators`, and a stateful
        collector ``postproc`` module (a learned baseline and its optimizer): a trainer built
        with the same arguments and given this via :meth:`load_state_dict` continues
        bit-identically. Loadable with ``torch.load(..., weights_only=True)``.
        """
        return {
            "iteration": self.iteration,
            "copies": {k: v.detach().clone() for k, v in self.copies.state_dict().items()},
            "optimizer": copy.deepcopy(self.optimizer.state_dict()),
            "scheduler": copy.deepcopy(self.scheduler.state_dict()),
            "consensus": None if self.consensus is None else dict(self.consensus.state_dict()),
            "rng": {k: g.get_state() for k, g in self.generators().items()},
            "postproc": _module_state(getattr(self.collector, "postproc", None)),
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore a :meth:`state_dict` in place (the optimizer keeps its parameters)."""
        need = ("iteration", "copies", "optimizer", "scheduler", "consensus", "rng")
        missing = [k for k in need if k not in state]
        if missing:
            raise KeyError(f"trainer state is missing {missing}; expected the keys {list(need)}.")
        own = self.copies.state_dict()
        saved = state["copies"]
        if set(saved) != set(own):
            raise ValueError(
                f"trainer state has parameter copies {sorted(saved)}, this trainer has "
                f"{sorted(own)}: it was saved from a different policy."
            )
        for k, v in own.items():
            if tuple(saved[k].shape) != tuple(v.shape):
                raise ValueError(
                    f"trainer state copies[{k!r}] has shape {tuple(saved[k].shape)}, this "
                    f"trainer's is {tuple(v.shape)} ([R, N, N, *P]): it was saved with other "
                    "n_replications / n_agents."
                )
        if (state["consensus"] is None) != (self.consensus is None):
            raise ValueError(
                "trainer state and trainer disagree on consensus (coupled vs independent policy)."
            )
        gens = self.generators()
        if set(state["rng"]) != set(gens):
            raise ValueError(
                f"trainer state has random streams {sorted(state['rng'])}, this trainer has "
                f"{sorted(gens)}."
            )
        with torch.no_grad():
            for k, v in own.items():
                v.copy_(saved[k])
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        if self.consensus is not None:
            self.consensus.load_state_dict(state["consensus"])
        for k, g in gens.items():
            g.set_state(state["rng"][k])
        _load_module_state(getattr(self.collector, "postproc", None), state.get("postproc"))
        self.iteration = int(state["iteration"])

    def step(self) -> TensorDict:
        """Runs one iteration and returns its metrics (batch ``[*R]``)."""
        batch = self.collector.collect()
        self.optimizer.zero_grad(set_to_none=True)
        out = self.loss(batch)
        out["loss_netpg"].backward()
        grad_norm = mean_holder_norm(holder_gradient_sq_norm(self.copies), -1)
        alpha = self.optimizer.param_groups[0]["lr"]
        self.optimizer.step()
        self.scheduler.step()
        if self.consensus is not None:
            self.consensus.mix_(self.copies, step=self.iteration)
        self.iteration += 1
        rep = self.copies.batch_size[:-2]
        with torch.no_grad():
            err = belief_error(self.copies) if self.consensus is not None else torch.zeros(rep)
        metrics = TensorDict(
            {
                "reward": out["reward_estimate"].detach(),
                "return_estimate": out["return_estimate"].detach(),
                "grad_norm": grad_norm.detach(),
                "belief_error": err,
                "alpha": torch.full(rep, alpha),
                "env_steps": batch["env_steps"].to(torch.float32),
            },
            batch_size=rep,
        )
        if self.guard is not None:
            self.guard(self, metrics)
        return metrics

    def train(
        self,
        n_iterations: int,
        *,
        callback: Callable[[int, TensorDict], None] | None = None,
        progress: bool = False,
    ) -> TensorDict:
        """Runs ``n_iterations`` and returns the stacked metrics ``[T, *R]``."""
        if n_iterations < 1:
            raise ValueError(f"n_iterations={n_iterations} must be >= 1.")
        it = range(n_iterations)
        if progress:
            from tqdm.auto import tqdm

            it = tqdm(it, desc="NetPG", unit="it")
        history = []
        for _ in it:
            m = self.step()
            history.append(m)
            if callback is not None:
                callback(self.iteration, m)
            if progress:
                it.set_postfix(reward=f"{m['reward'].mean().item():.3f}")
        return torch.stack(history, 0)
