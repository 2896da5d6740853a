"""The job-queue collector against the synchronous one (issue 12), side by side in one process.

    python benchmarks/job_queue.py            # ~6-10 minutes on a 2-core CPU
    python benchmarks/job_queue.py --quick    # ~1 minute (tiny counts; not written)

One torch thread (``torch.set_num_threads(1)``, on purpose: small tensors). For each
setup it builds the synchronous trainer (:class:`~netpg_torchrl.collectors.TwoHorizonCollector`)
and the job-queue one (:class:`~netpg_torchrl.collectors.JobQueueCollector`), warms
both up, then runs them (and TorchRL IPPO on the same env, or the plain synchronous
reference loop of ``sync_reference.py`` on the paper's setup) in interleaved *blocks*:
one block is ``R`` run-iterations of a NetPG trainer (one ``step()`` of the
synchronous trainer; ``step()`` calls of the queue until its runs have done ``R``
iterations between them) and one PPO iteration, so that the shared machine's load
hits every contender alike. It prints, with medians over blocks:

1. **lane utilisation**: the lane-steps that ran a job of the estimator over all
   lane-steps computed (synchronous: ``general_path.py``'s accounting of the used
   windows; queue: the collector's own ``busy_lane_steps / lane_steps``);
2. **CPU per used env step** of NetPG against IPPO's CPU per frame (VMAS balance, the
   PettingZoo newsvendor), and per computed step;
3. **run-iterations per CPU second** of the newsvendor TorchRL pipeline (R=100, N=5,
   advantage; both collectors, and the queue with ``sampler="tables"``: the same policy
   drawn from cached pre-shifted tables, other draws) against the synchronous reference
   loop.

NetPG on the drop-in envs: 4 runs x 32 samples per iteration on both collectors (the
queue with ``S`` lanes per run, ``S = 8`` the builder's default ``M // 4``); IPPO with
``general_path.py``'s PPO settings.

Output: ``benchmarks/results/job_queue/results.json``.
"""

from __future__ import annotations

import argparse
import statistics
import time
import warnings
from pathlib import Path

from _common import ROOT, start_run, write_json
from general_path import (  # noqa: E402
    build_ippo,
    capture_batches,
    pz_newsvendor_fn,
    summarize_use,
    vmas_balance_fn,
)

OUT = ROOT / "benchmarks" / "results" / "job_queue" / "results.json"


def vmas_navigation_fn(*, n_envs: int, seed: int):
    """VMAS navigation as in ``examples/vmas_netpg.py``: 2 agents, 25 steps, continuous."""
    from torchrl.envs import VmasEnv

    return VmasEnv("navigation", num_envs=n_envs, continuous_actions=True, max_steps=25,
                   n_agents=2, collisions=False, seed=seed)  # fmt: skip


def ippo(env: str):
    """IPPO on ``env``: general_path.py's, and on navigation the comparison's PPO settings."""
    if env != "navigation":
        return build_ippo(env)
    from netpg_torchrl.baselines import PPOTrainer
    from netpg_torchrl.runs.comparison import ComparisonSettings, ppo_config

    s = ComparisonSettings()
    return PPOTrainer(vmas_navigation_fn, ppo_config(s.ppo, 0.9, 0), algorithm="ippo")


def build(env: str, collector: str, lanes_per_run: int | None = None):
    """Drop-in NetPG on ``env``, ``R=4`` runs x ``M=32`` samples, on either collector.

    Balance and navigation: the builder's defaults (balance as in general_path.py,
    navigation as in examples/vmas_netpg.py's env). PettingZoo newsvendor:
    ``examples/pettingzoo_netpg.py``'s step settings, the builder's ``batched="auto"``
    (one ``PettingZooBatchedEnv``).
    """
    from netpg_torchrl.trainers import make_dropin_netpg

    extra = {"collector": "sync"}
    if collector != "sync":
        extra = {"collector": "queue", "lanes_per_run": lanes_per_run}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        if env in ("balance", "navigation"):
            return make_dropin_netpg(
                vmas_balance_fn if env == "balance" else vmas_navigation_fn,
                n_replications=4,
                samples_per_run=32,
                seed=0,
                verbose=False,
                **extra,
            )
        return make_dropin_netpg(
            pz_newsvendor_fn,
            n_replications=4,
            samples_per_run=32,
            gamma=0.9,
            alpha0=0.1,
            seed=0,
            verbose=False,
            **extra,
        )


def newsvendor(collector: str, sampler: str = "softmax"):
    from netpg_torchrl.trainers.newsvendor import make_newsvendor_netpg

    return make_newsvendor_netpg(
        n_replications=100, n_agents=5, estimator="advantage", alpha0=0.1, collector=collector,
        sampler=sampler,
    )  # fmt: skip


class Contender:
    """One trainer and how to run one block of it and count its lane-steps."""

    def __init__(self, name: str, trainer, runs: int):
        self.name, self.trainer, self.runs = name, trainer, runs
        self.queue = bool(getattr(trainer, "asynchronous", False))
        self.batches = None if self.queue else capture_batches(trainer)
        self.cpu, self.used, self.computed = [], [], []

    def _counts(self):
        c = self.trainer.collector
        return c.busy_lane_steps, c.lane_steps

    def block(self) -> None:
        tr = self.trainer
        if self.queue:
            b0, s0 = self._counts()
            target = tr.run_iterations.sum() + self.runs
            cpu = time.process_time()
            while tr.run_iterations.sum() < target:
                tr.step()
            self.cpu.append(time.process_time() - cpu)
            b1, s1 = self._counts()
            self.used.append(b1 - b0)
            self.computed.append(s1 - s0)
        else:
            n0 = len(self.batches)
            cpu = time.process_time()
            tr.step()
            self.cpu.append(time.process_time() - cpu)
            use = summarize_use(self.batches[n0:])
            self.used.append(use["used"])
            self.computed.append(use["computed"])

    def summary(self) -> dict:
        per_used = [1e6 * c / u for c, u in zip(self.cpu, self.used)]
        per_comp = [1e6 * c / n for c, n in zip(self.cpu, self.computed)]
        return {
            "blocks": len(self.cpu),
            "cpu_s_per_block": self.cpu,
            "run_iterations_per_block": self.runs,
            "cpu_ms_per_run_iteration": 1e3 * statistics.median(self.cpu) / self.runs,
            "utilisation": sum(self.used) / sum(self.computed),
            "cpu_us_per_used_step": statistics.median(per_used),
            "cpu_us_per_computed_step": statistics.median(per_comp),
        }


class PPOContender:
    def __init__(self, trainer):
        self.trainer, self.cpu, self.frames = trainer, [], []

    def block(self) -> None:
        f0, cpu = self.trainer.frames, time.process_time()
        self.trainer.step()
        self.cpu.append(time.process_time() - cpu)
        self.frames.append(self.trainer.frames - f0)

    def summary(self) -> dict:
        return {
            "blocks": len(self.cpu),
            "cpu_us_per_frame": statistics.median(
                1e6 * c / f for c, f in zip(self.cpu, self.frames)
            ),
        }


class SyncReferenceContender:
    def __init__(self, runs: int):
        from sync_reference import SyncReference

        self.ref, self.runs, self.cpu = SyncReference(n_replications=runs, n_agents=5), runs, []

    def block(self) -> None:
        cpu = time.process_time()
        self.ref.iteration()
        self.cpu.append(time.process_time() - cpu)

    def summary(self) -> dict:
        return {
            "blocks": len(self.cpu),
            "cpu_ms_per_run_iteration": 1e3 * statistics.median(self.cpu) / self.runs,
        }


def race(contenders: dict, warm: int, blocks: int) -> dict:
    for c in contenders.values():
        for _ in range(warm):
            c.block()
        if hasattr(c, "cpu"):
            c.cpu.clear()
        for attr in ("used", "computed", "frames"):
            if hasattr(c, attr):
                getattr(c, attr).clear()
    for _ in range(blocks):
        for c in contenders.values():
            c.block()
    return {name: c.summary() for name, c in contenders.items()}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument(
        "--envs", default="newsvendor,balance,navigation,pettingzoo",
        help="comma-separated subset of newsvendor, balance, navigation, pettingzoo",
    )  # fmt: skip
    args = ap.parse_args(argv)
    result = start_run(args.quick)
    blocks, warm = (2, 1) if args.quick else (8, 2)

    envs = args.envs.split(",")
    if "newsvendor" in envs:
        result["newsvendor"] = pipeline_race(warm, blocks)
    lanes = {"balance": (8, 16, 32), "navigation": (8, 16, 32), "pettingzoo": (8, 16)}
    for env in [e for e in envs if e in lanes]:
        result[env] = dropin_race(env, lanes[env], warm, blocks)
    # merge: keeps the envs not rerun
    write_json(args.out or (None if args.quick else OUT), result, merge=True)
    return result


def pipeline_race(warm: int, blocks: int) -> dict:
    print("== newsvendor TorchRL pipeline (R=100, N=5, advantage) vs the sync reference ==")
    res = race(
        {
            "sync_reference": SyncReferenceContender(100),
            "pipeline_sync": Contender("sync", newsvendor("sync"), 100),
            "pipeline_queue": Contender("queue", newsvendor("queue"), 100),
            "pipeline_queue_tables": Contender("tables", newsvendor("queue", "tables"), 100),
        },
        warm,
        blocks,
    )
    ref = res["sync_reference"]["cpu_ms_per_run_iteration"]
    for k in ("pipeline_sync", "pipeline_queue", "pipeline_queue_tables"):
        res[k]["speed_vs_sync_reference"] = ref / res[k]["cpu_ms_per_run_iteration"]
        print(
            f"  {k:21s} {res[k]['cpu_ms_per_run_iteration']:.3f} ms/run-it "
            f"({res[k]['speed_vs_sync_reference']:.2f}x the reference's {ref:.3f}), "
            f"utilisation {res[k]['utilisation']:.1%}"
        )
    return res


def dropin_race(env: str, lanes: tuple[int, ...], warm: int, blocks: int) -> dict:
    print(f"== drop-in on {env} (R=4 x M=32): NetPG sync / queue (S lanes per run) vs IPPO ==")
    cont = {"ippo": PPOContender(ippo(env))}
    cont["netpg_sync"] = Contender("sync", build(env, "sync"), 4)
    for s in lanes:
        cont[f"netpg_queue_S{s}"] = Contender("queue", build(env, "queue", s), 4)
    res = race(cont, warm, blocks)
    ippo_us = res["ippo"]["cpu_us_per_frame"]
    print(f"  ippo            {ippo_us:.0f} us per frame")
    for k, v in res.items():
        if k == "ippo":
            continue
        v["used_step_vs_ippo_frame"] = v["cpu_us_per_used_step"] / ippo_us
        print(
            f"  {k:15s} {v['cpu_us_per_used_step']:.0f} us per used step "
            f"({v['used_step_vs_ippo_frame']:.2f}x IPPO), {v['cpu_us_per_computed_step']:.0f} "
            f"per computed, utilisation {v['utilisation']:.1%}"
        )
    return res


if __name__ == "__main__":
    main()
