"""Decentralised NetPG vs the single-process trainer: memory, bytes per iteration, wall time.

For each N, one launch of N + 1 ranks (gloo, 127.0.0.1) runs the same MLP policy
(``make_coupled_policy``'s architecture: obs ``1 + N`` -> hidden ``--cells`` (tanh) ->
``K = N`` logits) on the newsvendor game over a ring, a star and the complete graph;
the single-process :class:`~netpg_torchrl.trainers.NetPGTrainer` runs the same
configuration in its own process, side by side, in the same script run.

Reported per N: peak RSS per agent process and of the single-process trainer; the
parameter tensors each holds (``R N P`` floats per agent against ``R N^2 P``); consensus
bytes per agent and iteration by graph (degree); wall time per iteration; the
env round-trip latency (one observation out to every agent and one action back) and
the time split of the env rank and of an agent (where the time goes).

    python benchmarks/distributed_scaling.py --agents 3 5 8 --iterations 4

On a machine with fewer cores than N + 1 ranks every number that involves time is
oversubscribed: say so next to it (the script prints the core count).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import multiprocessing
import os
import time
from pathlib import Path

import torch

from netpg_torchrl.distributed import DecentralisedConfig, launch

OUT = Path(__file__).parent / "results" / "distributed"


def n_params(n: int, cells: tuple[int, ...]) -> int:
    sizes = [1 + n, *cells, n]
    return sum(a * b + b for a, b in zip(sizes[:-1], sizes[1:]))


def _single(cfg: DecentralisedConfig, queue) -> None:
    """The single-process trainer on the same game, policy and graph (run in a fresh process)."""
    import resource

    torch.set_num_threads(1)
    from netpg_torchrl.collectors import TwoHorizonCollector, lanes_for
    from netpg_torchrl.envs import NewsvendorEnv
    from netpg_torchrl.graphs import graph_from_name
    from netpg_torchrl.modules import make_coupled_policy
    from netpg_torchrl.objectives import NetPGLoss
    from netpg_torchrl.trainers import NetPGTrainer
    from netpg_torchrl.transforms import ConsensusTransform

    env = NewsvendorEnv(
        n_agents=cfg.n_agents,
        batch_size=[cfg.n_replications, lanes_for(cfg.estimator)],
        seed=cfg.seed,
    )
    policy = make_coupled_policy(
        env,
        n_replications=cfg.n_replications,
        num_cells=cfg.num_cells,
        generator=torch.Generator().manual_seed(1),
    )
    collector = TwoHorizonCollector(
        env,
        policy,
        gamma=cfg.gamma,
        estimator=cfg.estimator,
        generator=torch.Generator().manual_seed(2),
    )
    loss = NetPGLoss(policy, estimator=cfg.estimator, gamma=cfg.gamma)
    consensus = ConsensusTransform(graph_from_name(cfg.topology, cfg.n_agents), weights=cfg.weights)
    trainer = NetPGTrainer(collector=collector, loss=loss, consensus=consensus, alpha0=cfg.alpha0)
    trainer.step()  # warm-up (first-call overheads), as the decentralised run's first iteration
    start = time.perf_counter()
    for _ in range(cfg.n_iterations - 1):
        trainer.step()
    per_it = (time.perf_counter() - start) / max(cfg.n_iterations - 1, 1)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    queue.put({"seconds_per_iteration": per_it, "peak_rss_mb": peak})


def single_process(cfg: DecentralisedConfig) -> dict:
    ctx = multiprocessing.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=_single, args=(cfg, q))
    p.start()
    out = q.get(timeout=600)
    p.join(30)
    return out


def decentralised(cfg: DecentralisedConfig, topologies: list[str]) -> dict:
    cfgs = [dataclasses.replace(cfg, topology=t) for t in topologies]
    results = launch(cfgs, timeout=900)
    rows = {}
    for t, res in zip(topologies, results):
        if res.errors:
            raise RuntimeError(f"{t}: {res.errors}")
        c = res.comm
        env_t = res.results[0]["timers"]
        agent_t = res.results[1]["timers"]
        its = cfg.n_iterations
        rows[t] = {
            "consensus_bytes_per_agent_iteration": float(c["consensus_bytes"].float().mean()),
            "consensus_messages_per_agent_iteration": float(c["consensus_messages"].float().mean()),
            "env_bytes_per_agent_iteration": float(c["env_bytes"].float().mean()),
            "seconds_per_iteration": (env_t["collect"] + env_t["batch_and_metrics"]) / its,
            "round_trip_ms": 1e3 * env_t["round_trips"] / env_t["n_round_trips"],
            "env_timers_per_iteration": {k: v / its for k, v in env_t.items()},
            "agent0_timers_per_iteration": {k: v / its for k, v in agent_t.items()},
        }
    first = results[0]
    rows["peak_rss_mb"] = {
        "env": first.results[0]["peak_rss_mb"],
        "agent_max": max(first.results[r]["peak_rss_mb"] for r in range(1, cfg.world_size)),
    }
    return rows


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--agents", type=int, nargs="+", default=[3, 5, 8])
    p.add_argument("--iterations", type=int, default=4)
    p.add_argument("--replications", type=int, default=4)
    p.add_argument("--cells", type=int, nargs="+", default=[64, 64])
    p.add_argument("--topologies", nargs="+", default=["ring", "star", "complete"])
    p.add_argument("--tag", default="scaling", help="output name under results/distributed/")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    cores = os.cpu_count()
    report = {"cores": cores, "cells": args.cells, "replications": args.replications, "runs": {}}
    for n in args.agents:
        cfg = DecentralisedConfig(
            env="newsvendor_mlp",
            n_agents=n,
            n_replications=args.replications,
            n_iterations=args.iterations,
            num_cells=tuple(args.cells),
            diagnostics=False,
            peer_timeout=60.0,
            estimator="advantage",
        )
        t0 = time.perf_counter()
        dec = decentralised(cfg, args.topologies)
        single = single_process(dataclasses.replace(cfg, topology=args.topologies[0]))
        pn = n_params(n, tuple(args.cells))
        report["runs"][n] = {
            "params_per_agent": pn,
            "row_floats_per_agent": args.replications * n * pn,
            "copies_floats_single_process": args.replications * n * n * pn,
            "decentralised": dec,
            "single_process": single,
            "bench_seconds": time.perf_counter() - t0,
        }
        print(json.dumps({n: report["runs"][n]}, indent=1), flush=True)
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / f"{args.tag}.json").write_text(json.dumps(report, indent=1))
    lines = [
        f"# Decentralised scaling ({cores} cores; N+1 ranks oversubscribe them: times are not per-core)",
        "",
        f"MLP [1+N, {', '.join(map(str, args.cells))}, K=N] (tanh) per agent, R = {args.replications}, advantage estimator, "
        f"{args.iterations} iterations, gloo on 127.0.0.1, 1 thread per rank.",
        "",
        "| N | P/agent | peak RSS agent (MiB) | peak RSS env (MiB) | peak RSS single (MiB) | "
        "row floats/agent | copies floats single | s/it dec (ring) | s/it single | "
        "round trip (ms) | "
        + " | ".join(f"consensus B/agent/it {t}" for t in args.topologies)
        + " |",
        "|" + "---|" * (10 + len(args.topologies)),
    ]
    for n, r in report["runs"].items():
        d, s = r["decentralised"], r["single_process"]
        t0 = args.topologies[0]
        lines.append(
            f"| {n} | {r['params_per_agent']} | {d['peak_rss_mb']['agent_max']:.0f} | "
            f"{d['peak_rss_mb']['env']:.0f} | {s['peak_rss_mb']:.0f} | {r['row_floats_per_agent']} | "
            f"{r['copies_floats_single_process']} | {d[t0]['seconds_per_iteration']:.3f} | "
            f"{s['seconds_per_iteration']:.3f} | {d[t0]['round_trip_ms']:.2f} | "
            + " | ".join(
                f"{d[t]['consensus_bytes_per_agent_iteration']:.0f}" for t in args.topologies
            )
            + " |"
        )
    (OUT / f"{args.tag}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
