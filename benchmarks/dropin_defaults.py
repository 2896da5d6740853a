"""The drop-in builder's defaults against TorchRL IPPO, side by side in one process (issue 12).

    python benchmarks/dropin_defaults.py            # ~5-8 minutes on a 2-core CPU
    python benchmarks/dropin_defaults.py --quick    # ~1 minute (tiny counts; not written)

The issue's yardstick is "NetPG drop-in CPU time per env step used by the estimator <=
TorchRL IPPO's CPU per frame on the same env, with the defaults the drop-in builder
picks", and "the fraction of computed lane-steps the estimator uses >= 80%". This
script builds ``make_dropin_netpg(env_fn, n_replications=4, seed=0)`` with nothing else
set (so: the job queue, ``samples_per_run = DEFAULT_SAMPLES_PER_RUN``, ``lanes_per_run =
M // 4``, the estimator the env allows), the former recommendation (synchronous, ``M =
32``) and the former queue default (``M = 32`` on 8 lanes per run) for reference, and
TorchRL IPPO (``general_path.py``'s PPO settings; on navigation the comparison's), and
runs them in interleaved blocks (:func:`job_queue.race`: one block is 4 run-iterations
of a NetPG trainer, or one PPO iteration) on VMAS balance, VMAS navigation and the
PettingZoo newsvendor (``batched="auto"``: one ``PettingZooBatchedEnv``). One torch
thread (``torch.set_num_threads(1)``, on purpose: small tensors). Medians over blocks.

Output: ``benchmarks/results/dropin_defaults/results.json``.
"""

from __future__ import annotations

import argparse
import warnings
from pathlib import Path

from _common import ROOT, start_run, write_json
from general_path import pz_newsvendor_fn, vmas_balance_fn  # noqa: E402
from job_queue import Contender, PPOContender, ippo, race, vmas_navigation_fn  # noqa: E402

OUT = ROOT / "benchmarks" / "results" / "dropin_defaults" / "results.json"
FACTORIES = {
    "balance": vmas_balance_fn,
    "navigation": vmas_navigation_fn,
    "pettingzoo": pz_newsvendor_fn,
}
#: the contenders besides the defaults: name -> make_dropin_netpg keywords
REFERENCES = {
    "sync_m32": dict(collector="sync", samples_per_run=32),
    "queue_m32_s8": dict(collector="queue", samples_per_run=32, lanes_per_run=8),
}


def build(env: str, **kw):
    """``make_dropin_netpg`` on ``env`` with 4 runs, seed 0 and only ``kw`` set.

    The PettingZoo newsvendor gets ``examples/pettingzoo_netpg.py``'s step settings
    (``gamma=0.9, alpha0=0.1``; they do not change the cost of a step).
    """
    from netpg_torchrl.trainers import make_dropin_netpg

    extra = dict(gamma=0.9, alpha0=0.1) if env == "pettingzoo" else {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return make_dropin_netpg(
            FACTORIES[env], n_replications=4, seed=0, verbose=False, **extra, **kw
        )


def settings(trainer) -> dict:
    """What the builder picked: collector, samples per run, lanes per run, estimator."""
    col = trainer.collector
    queue = bool(getattr(trainer, "asynchronous", False))
    bs = col.env.batch_size  # queue [R, S]; sync [R, L] or [R, M, L]
    return {
        "collector": "queue" if queue else "sync",
        "samples_per_run": col.samples_per_run if queue else (bs[1] if len(bs) == 3 else 1),
        "lanes_per_run": int(col.lanes) if queue else None,
        "estimator": trainer.estimator,
    }


def env_race(env: str, warm: int, blocks: int) -> dict:
    print(f"== {env}: drop-in defaults (R=4) vs references vs IPPO ==", flush=True)
    default = build(env)
    cont = {"ippo": PPOContender(ippo(env)), "default": Contender("default", default, 4)}
    picked = {"default": settings(default)}
    for name, kw in REFERENCES.items():
        tr = build(env, **kw)
        picked[name] = settings(tr)
        cont[name] = Contender(name, tr, 4)
    res = race(cont, warm, blocks)
    ippo_us = res["ippo"]["cpu_us_per_frame"]
    print(f"  ippo          {ippo_us:.0f} us per frame")
    for name, v in res.items():
        if name == "ippo":
            continue
        v["settings"] = picked[name]
        v["used_step_vs_ippo_frame"] = v["cpu_us_per_used_step"] / ippo_us
        print(
            f"  {name:13s} {v['cpu_us_per_used_step']:.0f} us per used step "
            f"({v['used_step_vs_ippo_frame']:.2f}x IPPO), utilisation {v['utilisation']:.1%}, "
            f"{v['cpu_ms_per_run_iteration']:.0f} ms per run-iteration  {picked[name]}",
            flush=True,
        )
    return res


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--envs", default="balance,navigation,pettingzoo")
    args = ap.parse_args(argv)
    result = start_run(args.quick)
    blocks, warm = (2, 1) if args.quick else (8, 2)
    for env in args.envs.split(","):
        if env not in FACTORIES:
            raise SystemExit(f"--envs: {env!r} is not one of {sorted(FACTORIES)}")
        result[env] = env_race(env, warm, blocks)
    write_json(args.out or (None if args.quick else OUT), result, merge=True)
    return result


if __name__ == "__main__":
    main()
