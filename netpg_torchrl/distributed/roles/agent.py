"""Agent ``i``: its own ``theta_i``, belief row, optimizer, schedule and stream; acts, learns, mixes."""

from __future__ import annotations

import os
import time
from collections import defaultdict
from typing import Any

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictParams

from netpg_torchrl.distributed.agent_policy import AgentPolicy
from netpg_torchrl.distributed.checkpoint import load_rank, save_rank
from netpg_torchrl.distributed.comm import KIND, Communicator, PeerFailure
from netpg_torchrl.distributed.config import DecentralisedConfig
from netpg_torchrl.distributed.faults import RealisedGraph
from netpg_torchrl.distributed.setup import build_agent, build_graph
from netpg_torchrl.functional.returns import estimate_return, gradient_scale
from netpg_torchrl.graphs.weights import weights_from_name
from netpg_torchrl.objectives.schedules import PolynomialDecay
from netpg_torchrl.transforms.consensus import consensus_row_mix

__all__ = ["AgentRank", "spec_tensor", "read_spec"]

_DTYPES = [torch.float32, torch.float64, torch.int64, torch.int32, torch.bool, torch.uint8]


def spec_tensor(lanes: int, obs_dim: int, obs_dtype, act_shape, act_dtype) -> torch.Tensor:
    """The start-up handshake: ``int64 [L, d, obs dtype, action dtype, len(A), *A]``."""
    return torch.tensor(
        [
            lanes,
            obs_dim,
            _DTYPES.index(obs_dtype),
            _DTYPES.index(act_dtype),
            len(act_shape),
            *act_shape,
        ],
        dtype=torch.int64,
    )


def read_spec(t: torch.Tensor) -> dict[str, Any]:
    v = t.tolist()
    n = v[4]
    return dict(
        lanes=v[0],
        obs_dim=v[1],
        obs_dtype=_DTYPES[v[2]],
        act_dtype=_DTYPES[v[3]],
        act_shape=tuple(v[5 : 5 + n]),
    )


class AgentRank:
    """Rank ``i + 1``: Algorithm ``alg_DFP`` for agent ``i`` alone.

    Holds ``row`` = ``hat(theta)^i`` (batch ``[*R, N_owner]``; entry ``i`` is ``theta_i``),
    an SGD optimizer with the ``alpha_0 / t^beta`` schedule on it, and its own action
    stream. Per iteration ``t``: answer the env's observations with actions (eq.
    ``eq_policy``, own view), receive ``s_T1``, ``a_T1`` and its own return pieces,
    step ``theta_i`` along eq. ``eq_def_sg``, then consensus with the in-neighbours of
    ``G_t`` (eq. ``eq_local_update``), then (with ``diagnostics``) send each owner ``j``
    the belief about ``j``, and report norms and counters to the env.
    """

    def __init__(self, cfg: DecentralisedConfig, comm: Communicator, agent: int):
        self.cfg, self.comm, self.agent = cfg, comm, int(agent)
        setup = build_agent(cfg, agent)
        self.row = TensorDictParams(setup.row)
        self.policy = AgentPolicy(
            setup.features, agent=agent, n_agents=cfg.n_agents, coupled=cfg.coupled
        )
        self.generator = setup.actions
        self.optimizer = torch.optim.SGD(self.row.parameters(), lr=float(cfg.alpha0))
        self.scheduler = PolynomialDecay(self.optimizer, beta=cfg.beta)
        self.scale = torch.tensor(
            gradient_scale(cfg.gamma, cfg.unbiased_scale), dtype=torch.float64
        )
        self.graph = None
        if cfg.coupled:
            self.graph = RealisedGraph(build_graph(cfg), link_drop=cfg.link_drop, seed=cfg.seed)
        self.rule = weights_from_name(cfg.weights)
        self.iteration = 0
        self.spec: dict[str, Any] | None = None
        self.timers: dict[str, float] = defaultdict(float)
        # with comm.instrument: theta_i before and after each step
        self.theta_log: list[TensorDict] = []

    @property
    def rank(self) -> int:
        return self.agent + 1

    # ------------------------------------------------------------------ loop
    def run(self) -> dict[str, Any]:
        try:
            return self._run()
        except PeerFailure as err:
            raise self._verdict(err) from err
        except Exception as err:  # a bug or NaN here: tell the env, which aborts the others
            self._report(self.rank, self.iteration)
            raise RuntimeError(
                f"agent {self.agent} failed at step {self.iteration}: {err}"
            ) from err

    def _run(self) -> dict[str, Any]:
        cfg, comm = self.cfg, self.comm
        env_wait = 4 * cfg.peer_timeout
        h = comm.recv_header(0, -1, "start-up", channel="env", timeout=max(120.0, env_wait))
        comm.expect(h, "spec", 0, h.step)
        spec_buf = torch.zeros(h.a, dtype=torch.int64)
        comm.recv_payload(0, [spec_buf], -1, "start-up", channel="env")
        self.spec = read_spec(spec_buf)
        if h.step > 0:  # the env says from which step the run resumes
            self.load_state_dict(load_rank(cfg.checkpoint_dir, self.rank, h.step))
        while True:
            t = self.iteration
            h = comm.recv_header(0, t, "waiting for the env", channel="env", timeout=env_wait)
            if h.kind == KIND["done"]:
                return {
                    "iteration": self.iteration,
                    "row": self.row.data.clone(),
                    "timers": dict(self.timers),
                }
            if h.kind == KIND["obs"]:
                comm.expect(h, "obs", 0, t)
                self._act(t, h.b)
                continue
            comm.expect(h, "batch", 0, t)
            self._fault(t)
            self._learn(t)
            self.iteration += 1

    def _fault(self, t: int) -> None:
        f = self.cfg.fault
        if f is not None and int(f[0]) == self.rank and int(f[1]) == t:
            if f[2] == "die":
                os._exit(17)
            time.sleep(3600.0)  # "hang": the launcher kills it

    # ------------------------------------------------------------------- act
    def _obs_shape(self, lanes: tuple[int, ...]) -> tuple[int, ...]:
        n = self.cfg.n_agents if self.cfg.coupled else 1
        return (self.cfg.n_replications, *lanes, n, self.spec["obs_dim"])

    def _act(self, t: int, sub: int) -> None:
        comm, spec = self.comm, self.spec
        obs = torch.empty(self._obs_shape((spec["lanes"],)), dtype=spec["obs_dtype"])
        comm.recv_payload(0, [obs], t, f"observation {sub}", channel="env")
        start = time.perf_counter()
        with torch.no_grad():
            a = self.policy.act(self.row, obs, self.generator, self.cfg.streams == "shared")
        self.timers["act_compute"] += time.perf_counter() - start
        comm.send(0, "action", t, [a.to(spec["act_dtype"])], channel="env", b=sub)

    # ----------------------------------------------------------------- learn
    def _batch_buffers(self) -> dict[str, torch.Tensor]:
        cfg, spec = self.cfg, self.spec
        r = cfg.n_replications
        n = cfg.n_agents if cfg.coupled else 1
        bufs = {
            "obs": torch.empty(self._obs_shape(()), dtype=spec["obs_dtype"]),
            "action": torch.empty(r, n, *spec["act_shape"], dtype=spec["act_dtype"]),
            "q_value": torch.empty(r, 1),
        }
        if cfg.estimator in ("advantage", "td"):
            bufs["value"] = torch.empty(r, 1)
        if cfg.estimator == "td":
            bufs["reward_T1"] = torch.empty(r, 1)
            bufs["next_value"] = torch.empty(r, 1)
        bufs["valid"] = torch.empty(r, dtype=torch.uint8)
        return bufs

    def _learn(self, t: int) -> None:
        cfg, comm = self.cfg, self.comm
        bufs = self._batch_buffers()
        comm.recv_payload(0, list(bufs.values()), t, "batch", channel="env")
        if comm.instrument:
            self.theta_log.append(self._theta())
        start = time.perf_counter()
        r_hat = estimate_return(
            cfg.estimator,
            q_value=bufs["q_value"],
            value=bufs.get("value"),
            reward_t1=bufs.get("reward_T1"),
            next_value=bufs.get("next_value"),
            gamma=cfg.gamma,
        ).squeeze(-1)
        self.optimizer.zero_grad(set_to_none=True)
        score = self.policy.log_prob_sum(self.row, bufs["obs"], bufs["action"])  # [R]
        weight = (self.scale * r_hat) * bufs["valid"].to(torch.bool).to(r_hat.dtype)
        loss = -(weight * score).sum()  # eq_def_sg: -stopgrad(c hat R_i) sum_n log pi_n
        loss.backward()
        grad_sq = self._own_grad_sq()
        alpha = self.optimizer.param_groups[0]["lr"]
        self.optimizer.step()
        self.scheduler.step()
        tick = time.perf_counter()
        self.timers["gradient_compute"] += tick - start
        sq = None
        if cfg.coupled:
            self._consensus(t)
            tock = time.perf_counter()
            self.timers["consensus"] += tock - tick
            if cfg.diagnostics:
                sq = self._diagnostic(t)
                self.timers["diagnostic"] += time.perf_counter() - tock
        if comm.instrument:
            self.theta_log.append(self._theta())
        payload = [grad_sq, torch.tensor([alpha], dtype=torch.float64)]
        if sq is not None:
            payload.append(sq)
        if cfg.checkpoint_dir and (t + 1) % cfg.checkpoint_every == 0:
            save_rank(cfg.checkpoint_dir, self.rank, t + 1, self.state_dict(t + 1))
        size = comm.counter_tensor()  # placeholder of the right size for the count
        comm.count("env", [*payload, size])
        payload.append(comm.counter_tensor())
        comm.send(0, "metrics", t, payload, channel="env", a=len(payload), counted=False)
        comm.flush(t, "sending metrics")
        comm.reset_counters()

    def state_dict(self, iteration: int) -> dict[str, Any]:
        """Row (theta_i and beliefs), optimizer, schedule and random streams at ``iteration``."""
        graph = self.graph.graph if self.graph is not None else None
        gen = getattr(graph, "generator", None)
        return {
            "iteration": iteration,
            "row": self.row.data.clone(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "actions": self.generator.get_state(),
            "graph": None if gen is None else gen.get_state(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        with torch.no_grad():
            self.row.data.update_(state["row"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        self.generator.set_state(state["actions"])
        if state["graph"] is not None:
            self.graph.graph.generator.set_state(state["graph"])
        self.iteration = int(state["iteration"])

    def _theta(self) -> TensorDict:
        return self.row.data[:, self.policy.own].clone()

    def _own_grad_sq(self) -> torch.Tensor:
        total = None
        for leaf in self.row.values(include_nested=True, leaves_only=True):
            if leaf.grad is None:
                continue
            d = leaf.grad[:, self.policy.own]
            sq = d.pow(2).reshape(d.shape[0], -1).sum(-1)
            total = sq if total is None else total + sq
        return total

    # ------------------------------------------------------------- consensus
    def _consensus(self, t: int) -> None:
        """Eq. ``eq_local_update`` for holder ``i``: row i of ``W_t``, own entry pinned."""
        comm, i = self.comm, self.agent
        planned, adj = self.graph.adjacency(t)
        nbrs = adj[i].nonzero().flatten().tolist()
        comm.dropped += int(planned[i].sum()) - len(nbrs)
        data = self.row.data
        keys = list(data.keys(include_nested=True, leaves_only=True))
        leaves = [data.get(k) for k in keys]
        for nb in nbrs:
            comm.send(nb + 1, "belief", t, leaves, channel="consensus")
        handles = [
            comm.post_message(nb + 1, [torch.empty_like(x) for x in leaves], channel="consensus")
            for nb in nbrs
        ]
        deadline = time.monotonic() + self.cfg.peer_timeout
        received = {
            nb: comm.finish_message(h, "belief", t, "consensus", deadline)
            for nb, h in zip(nbrs, handles)
        }
        comm.flush(t, "consensus")
        w = self.rule(adj, dtype=leaves[0].dtype)[i]  # [N]
        with torch.no_grad():
            for k, own in enumerate(leaves):
                rows = {nb: received[nb][k] for nb in nbrs}
                rows[i] = own
                own.copy_(consensus_row_mix(rows, w, i))  # eq_local_update, row i

    def _diagnostic(self, t: int) -> torch.Tensor:
        """``||theta_i - hat(theta)^l_i||^2`` for every holder ``l`` ``[R, N]``, from the holders' messages.

        Holder ``i`` sends owner ``j`` only its belief about ``j``; the owner compares with its own
        ``theta_i``. Off the graph, counted as "diagnostic" traffic, needed only for the metric.
        """
        comm, i, n = self.comm, self.agent, self.cfg.n_agents
        data = self.row.data
        keys = list(data.keys(include_nested=True, leaves_only=True))
        leaves = [data.get(k) for k in keys]
        others = [j for j in range(n) if j != i]
        for j in others:
            comm.send(j + 1, "diag", t, [x[:, j] for x in leaves], channel="diagnostic")
        handles = [
            comm.post_message(
                nb + 1, [torch.empty_like(x[:, i]) for x in leaves], channel="diagnostic"
            )
            for nb in others
        ]
        deadline = time.monotonic() + self.cfg.peer_timeout
        got = {
            nb: comm.finish_message(h, "diag", t, "belief-error diagnostic", deadline)
            for nb, h in zip(others, handles)
        }
        comm.flush(t, "belief-error diagnostic")
        r = self.cfg.n_replications
        cols = []
        for nb in range(n):
            if nb == i:
                cols.append(torch.zeros(r, dtype=leaves[0].dtype))
                continue
            total = None
            for k, x in enumerate(leaves):
                own = x[:, i]
                sq = (got[nb][k] - own).square().reshape(r, -1).sum(-1)
                total = sq if total is None else total + sq
            cols.append(total)
        return torch.stack(cols, -1)

    # --------------------------------------------------------------- failure
    def _report(self, dead: int, step: int) -> None:
        try:
            self.comm.send(0, "fail", step, channel="env", a=dead, counted=False)
        except RuntimeError:
            pass
        self.comm.drop_pending(1.0)

    def _verdict(self, err: PeerFailure) -> PeerFailure:
        """Report ``err`` to the env and wait for its verdict (the rank it found dead)."""
        if err.dead_rank == 0 or err.phase in ("abort", "fail"):
            return err
        self._report(err.dead_rank, err.step)
        try:
            h = self.comm.recv_header(
                0, err.step, "verdict", channel="env", timeout=4 * self.cfg.peer_timeout
            )
        except PeerFailure as env_err:
            return env_err
        if h.kind == KIND["abort"]:
            return PeerFailure(h.a, h.step, "abort", f"verdict of the env; this rank saw: {err}")
        return err
