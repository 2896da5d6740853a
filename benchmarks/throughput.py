"""Throughput of the NetPG implementations, side by side in one run.

    python benchmarks/throughput.py            # ~3-5 minutes on a 2-core CPU
    python benchmarks/throughput.py --quick    # seconds

Every measurement runs in a fresh subprocess (1 torch thread, chosen on purpose: it
was 10-20x faster than 2 threads for these small tensors) so that peak memory
(``ru_maxrss``) is per measurement. Prints:

1. lane-steps/s and iterations/s for N=5, R=100, advantage estimator, coupled
   policies, time-varying star, for
   * the fused engine (``FusedNewsvendorNetPG``), eager and with ``compile=True``
     (compilation happens in an untimed 2-iteration warm-up; its time is printed),
   * the plain synchronous reference loop (``benchmarks/sync_reference.py``),
   * the TorchRL pipeline (``TwoHorizonCollector`` + ``NetPGLoss`` + ``NetPGTrainer``),
   * TorchRL's standard ``Collector`` stepping ``NewsvendorEnv`` with the same
     ``CoupledPolicy`` (stepping only: it cannot run the two-horizon estimator),
   with ratios against the synchronous reference;
2. how the fused engine's cost grows with N (5, 10, 20, 50) and with the number of
   replications (1 ... 1000), with peak memory.

A lane-step is one env step of one rollout of one replication; for the fused engine
only the steps its rollouts use are counted (its idle slot-steps are not). "iterations/s" is
run-iterations per second: (replications x NetPG iterations) / wall time.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import resource
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))


def _fused(R, N, iters, estimator="advantage", compile=False):
    from netpg_torchrl.envs.newsvendor_math import NewsvendorParams
    from netpg_torchrl.fused import FusedNewsvendorNetPG, FusedRunSpec
    from netpg_torchrl.graphs import graph_from_name

    e = FusedNewsvendorNetPG(
        [FusedRunSpec("x", coupled=True, alpha0=0.1, graph=graph_from_name("tv_star", N))],
        n_replications=R,
        params=NewsvendorParams(n_agents=N),
        estimator=estimator,
        seed=0,
        compile=compile,
    )
    t = time.perf_counter()
    e.run(2)  # warm-up (and, with compile=True, the compilation), not timed
    warm = time.perf_counter() - t
    steps0 = e.lane_steps
    t = time.perf_counter()
    e.run(iters)
    dt = time.perf_counter() - t
    return {
        "wall_s": dt,
        "warmup_s": warm,
        "lane_steps": e.lane_steps - steps0,
        "run_iterations": R * iters,
    }


def _sync(R, N, iters):
    from sync_reference import SyncReference

    s = SyncReference(n_replications=R, n_agents=N)
    t = time.perf_counter()
    for _ in range(iters):
        s.iteration()
    dt = time.perf_counter() - t
    return {"wall_s": dt, "lane_steps": s.lane_steps, "run_iterations": R * iters}


def _torchrl_pipeline(R, N, iters):
    from netpg_torchrl.trainers.newsvendor import make_newsvendor_netpg

    tr = make_newsvendor_netpg(n_replications=R, n_agents=N, estimator="advantage", alpha0=0.1)
    t = time.perf_counter()
    steps = 0
    for _ in range(iters):
        m = tr.step()
        steps += int(m["env_steps"].sum())
    dt = time.perf_counter() - t
    return {"wall_s": dt, "lane_steps": steps, "run_iterations": R * iters}


def _torchrl_collector(R, N, frames):
    import torch
    from torchrl.collectors import Collector

    from netpg_torchrl.envs import NewsvendorEnv
    from netpg_torchrl.modules import (
        CoupledCategoricalHead,
        CoupledPolicy,
        InventoryLinearFeatures,
        make_belief_copies,
    )
    from netpg_torchrl.modules.beliefs import paper_parameters

    g = torch.Generator().manual_seed(0)
    head = CoupledCategoricalHead(
        make_belief_copies(paper_parameters(R, N, generator=g), generator=g),
        features=InventoryLinearFeatures(),
    )
    policy = CoupledPolicy(head, observation_key=("agents", "inventory"), generator=g)
    env = NewsvendorEnv(n_agents=N, batch_size=[R], seed=0)
    col = Collector(
        env,
        policy,
        frames_per_batch=R * 50,
        total_frames=frames,
        auto_register_policy_transforms=False,
    )
    t = time.perf_counter()
    n = 0
    for batch in col:
        n += batch.numel()
    dt = time.perf_counter() - t
    col.shutdown()
    return {"wall_s": dt, "lane_steps": n, "run_iterations": 0}


def _measure(args):
    name, kwargs = args
    import torch

    torch.set_num_threads(1)
    fn = {
        "fused": _fused,
        "fused_compiled": _fused,
        "sync": _sync,
        "torchrl_pipeline": _torchrl_pipeline,
        "torchrl_collector": _torchrl_collector,
    }[name]
    out = fn(**kwargs)
    out["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return out


def measure(name, repeats=1, **kwargs):
    ctx = mp.get_context("spawn")
    runs = []
    for _ in range(repeats):
        with ctx.Pool(1) as pool:
            runs.append(pool.apply(_measure, ((name, kwargs),)))
    rate = statistics.median(r["lane_steps"] / r["wall_s"] for r in runs)
    its = statistics.median(r["run_iterations"] / r["wall_s"] for r in runs)
    return {
        "name": name,
        **kwargs,
        "lane_steps_per_s": rate,
        "iterations_per_s": its,
        "wall_s": statistics.median(r["wall_s"] for r in runs),
        "peak_rss_mb": max(r["peak_rss_mb"] for r in runs),
        "warmup_s": statistics.median(r.get("warmup_s", 0.0) for r in runs),
        "repeats": repeats,
    }


def main(argv=None):
    p = argparse.ArgumentParser(description="NetPG throughput benchmark")
    p.add_argument("--quick", action="store_true")
    p.add_argument(
        "--repeats", type=int, default=3, help="repeats of the side-by-side runs (median reported)"
    )
    p.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "throughput.json")
    a = p.parse_args(argv)
    q = a.quick
    reps = 1 if q else a.repeats
    R = 10 if q else 100
    side = [
        measure("fused", reps, R=R, N=5, iters=5 if q else 100),
        measure("fused_compiled", reps, R=R, N=5, iters=5 if q else 100, compile=True),
        measure("sync", reps, R=R, N=5, iters=2 if q else 8),
        measure("torchrl_pipeline", reps, R=R, N=5, iters=2 if q else 8),
        measure("torchrl_collector", reps, R=R, N=5, frames=R * 100 if q else R * 2000),
    ]
    ref = side[2]
    print(f"\n== side by side: N=5, R={R}, advantage, coupled, tv_star (median of {reps}) ==")
    print(
        f"{'implementation':22s} {'lane-steps/s':>14s} {'iters/s':>10s} {'x lane-steps':>13s} {'x iters':>9s} {'peak MB':>8s}"
    )
    for r in side:
        if r.get("warmup_s"):
            print(f"  ({r['name']}: untimed warm-up {r['warmup_s']:.1f} s)")
        rl = r["lane_steps_per_s"] / ref["lane_steps_per_s"]
        ri = (
            r["iterations_per_s"] / ref["iterations_per_s"]
            if r["iterations_per_s"]
            else float("nan")
        )
        print(
            f"{r['name']:22s} {r['lane_steps_per_s']:14.0f} {r['iterations_per_s']:10.1f} {rl:13.2f} {ri:9.2f} {r['peak_rss_mb']:8.0f}"
        )
    scale_n = [
        measure("fused", 1, R=R, N=n, iters=3 if q else (20 if n <= 20 else 5))
        for n in (5, 10, 20, 50)
    ]
    print(f"\n== fused engine vs N (R={R}) ==")
    print(f"{'N':>4s} {'lane-steps/s':>14s} {'iters/s':>10s} {'us/lane-step':>13s} {'peak MB':>8s}")
    for r in scale_n:
        print(
            f"{r['N']:4d} {r['lane_steps_per_s']:14.0f} {r['iterations_per_s']:10.1f} {1e6 / r['lane_steps_per_s']:13.2f} {r['peak_rss_mb']:8.0f}"
        )
    scale_r = [
        measure("fused", 1, R=r, N=5, iters=(3 if q else 30) if r < 1000 else (2 if q else 20))
        for r in (1, 10, 100, 1000)
    ]
    print("\n== fused engine vs replications (N=5) ==")
    print(f"{'R':>5s} {'lane-steps/s':>14s} {'iters/s':>10s} {'us/lane-step':>13s} {'peak MB':>8s}")
    for r in scale_r:
        print(
            f"{r['R']:5d} {r['lane_steps_per_s']:14.0f} {r['iterations_per_s']:10.1f} {1e6 / r['lane_steps_per_s']:13.2f} {r['peak_rss_mb']:8.0f}"
        )
    doc = {
        "side_by_side": side,
        "reference": "sync",
        "scale_agents": scale_n,
        "scale_replications": scale_r,
    }
    if not q:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps(doc, indent=2))
        print(f"\nwrote {a.out}")
    return doc


if __name__ == "__main__":
    main()
