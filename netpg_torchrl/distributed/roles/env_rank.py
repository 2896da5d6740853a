"""Rank 0, the world: steps the batched env for every run and lane; holds no policy parameters."""

from __future__ import annotations

import time
from collections import defaultdict
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase

from netpg_torchrl.distributed.checkpoint import (
    CheckpointMissing,
    latest_step,
    load_rank,
    save_rank,
)
from netpg_torchrl.distributed.comm import KIND, Communicator, PeerFailure, role_name
from netpg_torchrl.distributed.config import DecentralisedConfig
from netpg_torchrl.distributed.faults import RealisedGraph
from netpg_torchrl.distributed.roles.agent import spec_tensor
from netpg_torchrl.distributed.setup import build_env, build_graph
from netpg_torchrl.functional.metrics import belief_error_from_sq
from netpg_torchrl.functional.returns import estimate_return

__all__ = ["COMM_METRICS", "EnvRank", "PolicyProxy"]

#: per agent and iteration, from each agent's own counters
COMM_METRICS = (
    "env_messages",
    "env_bytes",
    "consensus_messages",
    "consensus_bytes",
    "diagnostic_messages",
    "diagnostic_bytes",
    "dropped_links",
)


class PolicyProxy(TensorDictModuleBase):
    """The collector's policy on the env rank: sends each agent what it observes, gathers the joint action.

    Coupled agents need every agent's observation (eq. ``eq_policy``: ``x^i_j = f(hat(theta)^i_j,
    s_j)``; in the paper's Markov game every agent observes the state), so each agent gets the
    whole ``[*R, *L, N, d]``; independent agents get only their own ``[*R, *L, 1, d]``.
    """

    def __init__(self, env_rank: EnvRank, env, obs_key, action_key):
        super().__init__()
        self.env_rank = env_rank
        self.observation_key, self.action_key = obs_key, action_key
        self.in_keys, self.out_keys = [obs_key], [action_key]
        leaf = env.full_action_spec[action_key]
        nb = len(env.batch_size)
        self.act_shape = tuple(leaf.shape[nb + 1 :])
        self.act_dtype = leaf.dtype
        self.sub = 0

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        start = time.perf_counter()
        out = self._exchange(td)
        self.env_rank.timers["round_trips"] += time.perf_counter() - start
        self.env_rank.timers["n_round_trips"] += 1
        return out

    def _exchange(self, td: TensorDictBase) -> TensorDictBase:
        er = self.env_rank
        comm, cfg, t = er.comm, er.cfg, er.iteration
        obs = td.get(self.observation_key)
        n = cfg.n_agents
        self.sub += 1
        for i in range(n):
            payload = obs if cfg.coupled else obs[..., i : i + 1, :]
            comm.send(i + 1, "obs", t, [payload], channel="env", b=self.sub)
        shape = (*td.batch_size, *self.act_shape)
        handles = [
            comm.post_message(i + 1, [torch.empty(shape, dtype=self.act_dtype)], channel="env")
            for i in range(n)
        ]
        deadline = time.monotonic() + cfg.peer_timeout
        acts = [comm.finish_message(h, "action", t, "actions", deadline)[0] for h in handles]
        comm.flush(t, "observations")
        td.set(self.action_key, torch.stack(acts, td.batch_dims))
        return td


class EnvRank:
    """Rank 0: runs :class:`~netpg_torchrl.collectors.TwoHorizonCollector` with a :class:`PolicyProxy`.

    Per iteration ``t``: collect (one observation/action exchange per env step), send agent
    ``i`` the batch ``(s_T1, a_T1, hat Q_i, hat V_i, ...)`` (its own reward pieces only),
    compute the reward metrics, gather each agent's norms and counters, log. It never
    receives parameters (the agents send norms, step sizes and counters).
    """

    def __init__(self, cfg: DecentralisedConfig, comm: Communicator, logger=None):
        self.cfg, self.comm, self.logger = cfg, comm, logger
        self.iteration = 0
        self.setup = build_env(cfg, lambda env, o, a: PolicyProxy(self, env, o, a))
        self.collector = self.setup.collector
        self.proxy = self.collector.policy
        self.monitor = None
        if cfg.coupled:
            self.monitor = RealisedGraph(
                build_graph(cfg),
                link_drop=cfg.link_drop,
                seed=cfg.seed,
                window=cfg.connectivity_window,
            )
        self.timers: dict[str, float] = defaultdict(float)
        self.history: list[TensorDict] = []
        self.comm_history: list[torch.Tensor] = []
        self.env_comm: list[torch.Tensor] = []

    # ------------------------------------------------------------------ loop
    def run(self) -> dict[str, Any]:
        try:
            self._handshake()
            while self.iteration < self.cfg.n_iterations:
                self._iteration()
            for i in range(self.cfg.n_agents):
                self.comm.send(i + 1, "done", self.iteration, channel="env", counted=False)
            self.comm.flush(self.iteration, "done")
        except PeerFailure as err:
            self._abort(err.dead_rank, err.step)
            raise
        return self.result()

    def result(self) -> dict[str, Any]:
        metrics = torch.stack(self.history, 0) if self.history else None
        comm = torch.stack(self.comm_history, 0) if self.comm_history else None
        return {
            "metrics": metrics,
            "comm": None if comm is None else _comm_td(comm),
            "env_comm": torch.stack(self.env_comm, 0) if self.env_comm else None,
            "timers": dict(self.timers),
            "disconnected_windows": [] if self.monitor is None else list(self.monitor.disconnected),
        }

    def state_dict(self) -> dict[str, Any]:
        gen = getattr(self.monitor.graph, "generator", None) if self.monitor else None
        return {
            "iteration": self.iteration,
            "horizons": self.collector.generator.get_state(),
            "env_rng": self.setup.env.rng.get_state() if self.setup.env.rng is not None else None,
            "graph": None if gen is None else gen.get_state(),
            "history": list(self.history),
            "comm_history": list(self.comm_history),
            "env_comm": list(self.env_comm),
            "window": None if self.monitor is None else list(self.monitor._recent),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.iteration = int(state["iteration"])
        self.collector.generator.set_state(state["horizons"])
        if state["env_rng"] is not None:
            self.setup.env.rng.set_state(state["env_rng"])
        if state["graph"] is not None:
            self.monitor.graph.generator.set_state(state["graph"])
        self.history = list(state["history"])
        self.comm_history = list(state["comm_history"])
        self.env_comm = list(state["env_comm"])
        if self.monitor is not None:
            self.monitor._recent = list(state["window"])

    def _handshake(self) -> None:
        cfg = self.cfg
        if cfg.resume:
            step = latest_step(cfg.checkpoint_dir, 0) if cfg.checkpoint_dir else None
            if step is None:
                raise CheckpointMissing(f"--resume: no env checkpoint in {cfg.checkpoint_dir!r}.")
            self.load_state_dict(load_rank(cfg.checkpoint_dir, 0, step))
        env, proxy = self.setup.env, self.proxy
        nb = len(env.batch_size)
        ospec = env.observation_spec[self.setup.obs_key]
        spec = spec_tensor(
            env.batch_size[-1], ospec.shape[-1], ospec.dtype, proxy.act_shape, proxy.act_dtype
        )
        del nb
        for i in range(self.cfg.n_agents):
            self.comm.send(
                i + 1, "spec", self.iteration, [spec], channel="env", a=spec.numel(), counted=False
            )
        self.comm.flush(-1, "start-up")

    def _abort(self, dead: int, step: int) -> None:
        for r in range(1, self.cfg.world_size):
            if r != dead:
                try:
                    self.comm.send(r, "abort", step, channel="env", a=dead, counted=False)
                except RuntimeError:
                    pass
        self.comm.drop_pending(2.0)

    # ------------------------------------------------------------- iteration
    def _iteration(self) -> None:
        cfg, comm, t = self.cfg, self.comm, self.iteration
        self.proxy.sub = 0
        start = time.perf_counter()
        batch = self.collector.collect()
        self.timers["collect"] += time.perf_counter() - start
        start = time.perf_counter()
        g = self.setup.group
        q = batch.get((g, "q_value"))
        pieces = {"q_value": q}
        if cfg.estimator in ("advantage", "td"):
            pieces["value"] = batch.get((g, "value"))
        if cfg.estimator == "td":
            pieces["reward_T1"] = batch.get((g, "reward_T1"))
            pieces["next_value"] = batch.get((g, "next_value"))
        obs = batch.get(self.setup.obs_key)
        action = batch.get(self.setup.action_key)
        valid = batch.get("valid").to(torch.uint8)
        for i in range(cfg.n_agents):
            own = slice(None) if cfg.coupled else slice(i, i + 1)
            payload = [obs[:, own], action[:, own]]
            payload += [p[:, i] for p in pieces.values()]  # agent i's own reward pieces
            payload.append(valid)
            comm.send(i + 1, "batch", t, payload, channel="env")
        env_counts = torch.tensor([comm.counters["env"].messages, comm.counters["env"].bytes])
        comm.reset_counters()
        r_hat = estimate_return(
            cfg.estimator,
            q_value=q,
            value=pieces.get("value"),
            reward_t1=pieces.get("reward_T1"),
            next_value=pieces.get("next_value"),
            gamma=cfg.gamma,
        ).squeeze(-1)
        reports = self._gather(t)
        self.timers["batch_and_metrics"] += time.perf_counter() - start
        if self.monitor is not None:
            self.monitor.observe(t)
        rep = torch.Size([cfg.n_replications])
        grad_sq = torch.stack([r[0] for r in reports], -1)
        if cfg.coupled and cfg.diagnostics:
            err = belief_error_from_sq(torch.stack([r[2] for r in reports], -1))
        elif cfg.coupled:
            err = torch.full(rep, float("nan"))
        else:
            err = torch.zeros(rep)
        metrics = TensorDict(
            {
                "reward": q.squeeze(-1).mean(-1),
                "return_estimate": r_hat.mean(-1),
                "grad_norm": grad_sq.sqrt().mean(-1),
                "belief_error": err,
                "alpha": torch.full(rep, float(reports[0][1][0])),
                "env_steps": batch["env_steps"].to(torch.float32),
            },
            batch_size=rep,
        )
        counters = torch.stack([r[-1] for r in reports], 0)  # [N, 7]
        self.history.append(metrics)
        self.comm_history.append(counters)
        self.env_comm.append(env_counts)
        self.iteration += 1
        if cfg.checkpoint_dir and self.iteration % cfg.checkpoint_every == 0:
            save_rank(cfg.checkpoint_dir, 0, self.iteration, self.state_dict())
        if self.logger is not None:
            self._log(metrics, counters)

    def _gather(self, t: int) -> list[list[torch.Tensor]]:
        """Every agent's metrics message; a rank that sends none in time is the dead one."""
        cfg, comm = self.cfg, self.comm
        deadline = time.monotonic() + 3 * cfg.peer_timeout  # agents may wait 2 bounds first
        reported, silent = {}, []
        handles = {
            i: comm.post_message(i + 1, [], channel="env", step=t) for i in range(cfg.n_agents)
        }
        for (
            i,
            handle,
        ) in handles.items():  # all posted first: a silent rank costs the others no time
            try:
                h = comm.finish_header(handle, t, "metrics", deadline)
            except PeerFailure:
                silent.append(i + 1)
                continue
            if h.kind == KIND["fail"]:
                reported[i + 1] = h.a
        if silent or reported:
            dead = silent[0] if silent else sorted(reported.values())[0]
            raise PeerFailure(dead, t, "metrics", f"silent: {silent}, reports: {reported}")
        comm.flush(t, "batch")
        r = cfg.n_replications
        out = []
        for i in range(cfg.n_agents):
            bufs = [torch.empty(r), torch.empty(1, dtype=torch.float64)]
            if cfg.coupled and cfg.diagnostics:
                bufs.append(torch.empty(r, cfg.n_agents))
            bufs.append(torch.empty(7, dtype=torch.int64))
            comm.recv_payload(i + 1, bufs, t, "metrics", channel="env")
            out.append(bufs)
        return out

    def _log(self, metrics: TensorDict, counters: torch.Tensor) -> None:
        step = self.iteration
        for k, v in metrics.items():
            self.logger.log_scalar(k, float(v.mean()), step=step)
        for c, name in enumerate(COMM_METRICS):
            self.logger.log_scalar(f"comm/{name}", float(counters[:, c].sum()), step=step)


def _comm_td(counters: torch.Tensor) -> TensorDict:
    """``[T, N, 7]`` counters as a TensorDict ``[T, N]`` keyed by :data:`COMM_METRICS`."""
    return TensorDict(
        {name: counters[..., c] for c, name in enumerate(COMM_METRICS)},
        batch_size=counters.shape[:2],
    )


__all__ += ["role_name"]
