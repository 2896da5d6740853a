"""Routes for a PettingZoo ParallelEnv game into TorchRL, side by side (issue 12).

    python benchmarks/pettingzoo_route.py            # 12 minutes measured (2 loaded cores)
    python benchmarks/pettingzoo_route.py --quick    # < 1 minute (B = 8, 32; fewer repeats)

Everything runs in this one process on one torch thread (``torch.set_num_threads(1)``),
on the PettingZoo newsvendor (:class:`~netpg_torchrl.envs.NewsvendorParallelEnv`, 3
agents, no time limit: ``examples/pettingzoo_netpg.py``'s training env), always
through ``make_batched_env`` from one factory that returns ``PettingZooWrapper(game,
seed=seed)``:

1. **Env steps per second** at ``B = 8, 32, 128`` sub-envs (random actions drawn once,
   ``env.step`` + ``step_mdp`` as a collector does), routes:

   * ``serial``: ``PettingZooWrapper`` in a ``SerialEnv`` (``batched="serial"``, the
     drop-in builder's default today);
   * ``serial_fast``: the same with :class:`~netpg_torchrl.envs.FastPettingZooWrapper`
     (the wrapper without its per-step ``__getattr__`` scan and deep copies);
   * ``parallel``: TorchRL's multiprocess ``ParallelEnv``: ``batched="parallel"`` (one
     worker process per sub-env) at ``B = 8`` only (not with ``--quick``: 8 workers took
     57 s to start on the loaded machine), since ``B`` processes of torch do not fit a
     shared 2-core machine at 32 or 128; and ``parallel_2x``, two workers each holding a
     ``SerialEnv`` of ``B / 2`` (the layout that suits 2 cores), at every B (``--quick``:
     B = 8 only);
   * ``adapter``: :class:`~netpg_torchrl.envs.PettingZooBatchedEnv` (``batched="adapter"``).

   Repeats are interleaved (every route once, then again), each the same number of env
   steps; the numbers are medians over repeats of wall-clock steps/s (the ``parallel``
   routes' work is in other processes, so wall time is what compares; main-process CPU
   is recorded too). Ratios are against ``serial`` in the same repeat.
2. **One drop-in NetPG ``trainer.step()``**: ``make_dropin_netpg`` as
   ``benchmarks/general_path.py`` builds it (``R=2, samples_per_run=8``, gamma 0.9,
   alpha0 0.1, learned-baseline estimator; ``R=4 x 32`` too without ``--quick``) through
   ``serial``, ``serial_fast`` and ``adapter``: CPU (``time.process_time``) per env step
   computed (``env_steps`` of the step's metrics: every lane-step the collector ran),
   iterations interleaved, median over iterations after one untimed warm-up. The
   first step's metrics of the routes are compared: with the same seed they must be
   identical (the adapter gives the wrapper's trajectories).
3. Without ``--quick``: TorchRL IPPO (``PPOTrainer``, ``general_path.py``'s settings:
   16 sub-envs x 50 steps) CPU per frame through ``serial`` and ``adapter``, interleaved,
   and NetPG's adapter CPU per computed env step over IPPO's adapter CPU per frame.

Output: ``benchmarks/results/pettingzoo_route/results.json`` (not written with
``--quick`` unless ``--out`` is given). The machine is shared: the load average is
recorded before and after; compare ratios, not absolute numbers.
"""

from __future__ import annotations

import argparse
import functools
import statistics
import time
import warnings
from pathlib import Path

import torch
from _common import ROOT, start_run, write_json  # noqa: E402

OUT = ROOT / "benchmarks" / "results" / "pettingzoo_route" / "results.json"
N_AGENTS = 3


def game_fn(*, n_envs: int, seed: int, fast: bool = False):
    """The PettingZoo newsvendor (3 agents, no time limit) in a ``PettingZooWrapper``."""
    from torchrl.envs import PettingZooWrapper

    from netpg_torchrl.envs import FastPettingZooWrapper, NewsvendorParallelEnv

    cls = FastPettingZooWrapper if fast else PettingZooWrapper
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="PettingZoo in TorchRL is tested")
        return cls(NewsvendorParallelEnv(n_agents=N_AGENTS), seed=seed)


fast_game_fn = functools.partial(game_fn, fast=True)
fast_game_fn.__name__ = "fast_game_fn"  # make_batched_env names factories in errors


def _serial_half(b: int, seed: int):
    from netpg_torchrl.envs.batching import make_batched_env

    return make_batched_env(game_fn, (b,), seed=seed, batched="serial")


def build_route(route: str, B: int, seed: int = 0):
    from torchrl.envs import ParallelEnv

    from netpg_torchrl.envs.batching import make_batched_env

    if route == "serial":
        return make_batched_env(game_fn, (B,), seed=seed, batched="serial")
    if route == "serial_fast":
        return make_batched_env(fast_game_fn, (B,), seed=seed, batched="serial")
    if route == "parallel":
        return make_batched_env(game_fn, (B,), seed=seed, batched="parallel")
    if route == "parallel_2x":
        kw = [{"b": B // 2, "seed": seed + k * (B // 2)} for k in range(2)]
        return ParallelEnv(2, _serial_half, create_env_kwargs=kw)
    if route == "adapter":
        return make_batched_env(game_fn, (B,), seed=seed, batched="adapter")
    raise ValueError(route)


# --------------------------------------------------------------------- 1. env steps


def time_steps(env, actions: torch.Tensor, n_steps: int) -> dict:
    from torchrl.envs.utils import step_mdp

    key = env.action_keys[0]
    kw = dict(reward_keys=env.reward_keys, action_keys=env.action_keys, done_keys=env.done_keys)
    shape = env.full_action_spec[key].shape
    td = env.reset()
    cpu0, wall0 = time.process_time(), time.perf_counter()
    for t in range(n_steps):
        td.set(key, actions[t % len(actions)].reshape(shape))
        td = step_mdp(env.step(td), **kw)
    wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    n = n_steps * env.batch_size.numel()
    return {"env_steps": n, "wall_s": wall, "cpu_s": cpu, "steps_per_s": n / wall}


def env_stepping(sizes: list[int], repeats: int, budget: int, quick: bool) -> dict:
    out = {}
    for B in sizes:
        routes = ["serial", "serial_fast"]
        if B == 8 and not quick:
            routes.append("parallel")  # one process per sub-env: ~1 minute to start, loaded
        if B == 8 or not quick:
            routes.append("parallel_2x")
        routes.append("adapter")
        t0 = time.perf_counter()
        envs, build_s = {}, {}
        g = torch.Generator().manual_seed(0)
        actions = torch.randint(0, N_AGENTS, (8, B, N_AGENTS), generator=g)
        n_steps = max(2, budget // B)
        runs = {r: [] for r in routes}
        try:  # close the envs whatever happens: ParallelEnv workers must not outlive us
            for r in routes:
                b0 = time.perf_counter()
                envs[r] = build_route(r, B)
                envs[r].reset()  # starts ParallelEnv workers
                build_s[r] = time.perf_counter() - b0
            for r in routes:  # warm-up
                time_steps(envs[r], actions, 2)
            for _ in range(repeats):
                for r in routes:
                    runs[r].append(time_steps(envs[r], actions, n_steps))
        finally:
            for env in envs.values():
                env.close()
        res = {}
        for r in routes:
            sps = [x["steps_per_s"] for x in runs[r]]
            res[r] = {
                "steps_per_s_median": statistics.median(sps),
                "steps_per_s": sps,
                "main_process_cpu_us_per_step_median": statistics.median(
                    1e6 * x["cpu_s"] / x["env_steps"] for x in runs[r]
                ),
                "build_s": build_s[r],
                "ratio_vs_serial_median": statistics.median(
                    x["steps_per_s"] / s["steps_per_s"] for x, s in zip(runs[r], runs["serial"])
                ),
            }
        out[str(B)] = {
            "B": B,
            "steps_per_repeat": n_steps,
            "repeats": repeats,
            "routes": res,
            "wall_s": time.perf_counter() - t0,
        }
        line = ", ".join(
            f"{r} {res[r]['steps_per_s_median']:.0f}/s ({res[r]['ratio_vs_serial_median']:.2f}x)"
            for r in routes
        )
        print(f"  B={B:4d}: {line}", flush=True)
    return out


# --------------------------------------------------------------------- 2. trainer step


def build_trainer(route: str, R: int, M: int):
    from netpg_torchrl.trainers import make_dropin_netpg

    fn = fast_game_fn if route == "serial_fast" else game_fn
    batched = "adapter" if route == "adapter" else "serial"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return make_dropin_netpg(
            fn,
            n_replications=R,
            collector="sync",  # what this benchmark measures: the synchronous batch
            samples_per_run=M,
            gamma=0.9,
            alpha0=0.1,
            seed=0,
            verbose=False,
            batched=batched,
        )


def trainer_steps(R: int, M: int, iters: int) -> dict:
    routes = ("serial", "serial_fast", "adapter")
    trainers = {r: build_trainer(r, R, M) for r in routes}
    first = {r: trainers[r].step() for r in routes}  # warm-up, and the identity check
    identical = all(
        first["serial"].keys() == first[r].keys()
        and all(
            torch.equal(torch.as_tensor(v), torch.as_tensor(first[r][k]))
            for k, v in first["serial"].items()
        )
        for r in routes
    )
    cpu = {r: [] for r in routes}
    steps = {r: [] for r in routes}
    for _ in range(iters):
        for r in routes:
            c0 = time.process_time()
            m = trainers[r].step()
            cpu[r].append(time.process_time() - c0)
            steps[r].append(int(torch.as_tensor(m["env_steps"]).sum()))
    for tr in trainers.values():
        tr.collector.shutdown()
    per = {r: statistics.median(1e6 * c / s for c, s in zip(cpu[r], steps[r])) for r in routes}
    return {
        "setup": f"make_dropin_netpg(R={R}, samples_per_run={M}, gamma=0.9, alpha0=0.1, "
        "learned_baseline), PettingZoo newsvendor N=3",
        "iterations": iters,
        "first_step_metrics_identical": identical,
        "cpu_s_per_iteration": cpu,
        "env_steps_per_iteration": steps,
        "cpu_us_per_env_step_median": per,
        "ratio_serial_over_adapter": per["serial"] / per["adapter"],
        "ratio_serial_fast_over_adapter": per["serial_fast"] / per["adapter"],
        "ratio_serial_over_serial_fast": per["serial"] / per["serial_fast"],
    }


# --------------------------------------------------------------------- 3. IPPO


def ippo_per_frame(iters: int) -> dict:
    from netpg_torchrl.baselines import PPOTrainer
    from netpg_torchrl.envs.batching import make_batched_env
    from netpg_torchrl.runs.comparison import ComparisonSettings, ppo_config

    def fn_for(batched):
        def fn(*, n_envs: int, seed: int):
            return make_batched_env(game_fn, (n_envs,), seed=seed, batched=batched)

        return fn

    s = ComparisonSettings()
    cfg = ppo_config(dict(s.ppo, n_envs=16, frames_per_batch=800), 0.9, 0)
    routes = ("serial", "adapter")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ppo = {r: PPOTrainer(fn_for(r), cfg, algorithm="ippo", group="agent") for r in routes}
    for t in ppo.values():
        t.step()  # warm-up
    cpu, frames = {r: [] for r in routes}, {r: [] for r in routes}
    for _ in range(iters):
        for r in routes:
            f0, c0 = ppo[r].frames, time.process_time()
            ppo[r].step()
            cpu[r].append(time.process_time() - c0)
            frames[r].append(ppo[r].frames - f0)
    for t in ppo.values():
        t.collector.shutdown()
    per = {r: statistics.median(1e6 * c / f for c, f in zip(cpu[r], frames[r])) for r in routes}
    return {
        "setup": "PPOTrainer(algorithm='ippo'), comparison PPO settings, 16 sub-envs x 50 steps",
        "iterations": iters,
        "cpu_us_per_frame_median": per,
        "ratio_serial_over_adapter": per["serial"] / per["adapter"],
    }


# --------------------------------------------------------------------- main


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="B = 8, 32, fewer repeats (< 1 minute)")
    p.add_argument("--out", type=Path, default=None, help=f"JSON output (default {OUT})")
    a = p.parse_args(argv)
    q = a.quick
    t_start = time.perf_counter()
    doc = start_run(q)
    print("\n== 1. env steps/s (wall, median over interleaved repeats; x = ratio vs serial) ==")
    sizes = [8, 32] if q else [8, 32, 128]
    doc["env_steps"] = env_stepping(sizes, repeats=3 if q else 7, budget=128 if q else 512, quick=q)

    print("\n== 2. drop-in NetPG trainer.step(): CPU per computed env step ==")
    setups = [(2, 8)] if q else [(2, 8), (4, 32)]
    doc["trainer_step"] = {}
    for R, M in setups:
        res = trainer_steps(R, M, iters=2 if q else 6)
        doc["trainer_step"][f"R{R}xM{M}"] = res
        per = res["cpu_us_per_env_step_median"]
        print(
            f"  R={R} x M={M}: serial {per['serial']:.0f} us, serial_fast {per['serial_fast']:.0f} us, "
            f"adapter {per['adapter']:.0f} us per env step; serial / adapter "
            f"{res['ratio_serial_over_adapter']:.2f}x, serial / serial_fast "
            f"{res['ratio_serial_over_serial_fast']:.2f}x; first-step metrics identical: "
            f"{res['first_step_metrics_identical']}",
            flush=True,
        )

    if not q:
        print("\n== 3. IPPO CPU per frame through serial and adapter ==")
        ip = ippo_per_frame(iters=4)
        doc["ippo"] = ip
        per = ip["cpu_us_per_frame_median"]
        net = doc["trainer_step"]["R2xM8"]["cpu_us_per_env_step_median"]
        ip["netpg_adapter_R2xM8_over_ippo_adapter"] = net["adapter"] / per["adapter"]
        ip["netpg_serial_R2xM8_over_ippo_serial"] = net["serial"] / per["serial"]
        print(
            f"  IPPO serial {per['serial']:.0f} us, adapter {per['adapter']:.0f} us per frame "
            f"({ip['ratio_serial_over_adapter']:.2f}x); NetPG (R=2 x M=8) per computed env step "
            f"over IPPO per frame: serial {ip['netpg_serial_R2xM8_over_ippo_serial']:.2f}, "
            f"adapter {ip['netpg_adapter_R2xM8_over_ippo_adapter']:.2f}"
        )

    doc["wall_s"] = time.perf_counter() - t_start
    print(f"\nwall {doc['wall_s']:.0f} s")
    write_json(a.out if a.out is not None else (None if q else OUT), doc)
    return doc


if __name__ == "__main__":
    main()
