# ruff: noqa
# Scratch profile kept with its results (results.md here): cProfile of one coupled trainer.step() with the former example settings (sync collector).
import sys, time, cProfile, pstats, io

sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parents[3]))
import torch

torch.set_num_threads(1)
from examples.finite_mpg_netpg import parse_args, make_env_fn
from netpg_torchrl.trainers.dropin import make_dropin_netpg

M = int(sys.argv[1]) if len(sys.argv) > 1 else 4096
args = parse_args([])
env_fn = make_env_fn(args)
tr = make_dropin_netpg(
    env_fn,
    n_replications=4,
    collector="sync",
    samples_per_run=M,
    estimator="advantage",
    gamma=0.7,
    alpha0=2.0,
    beta=0.75,
    step_rule="normalized",
    growth_warning=None,
    coupled=True,
    topology="complete",
    seed=0,
    policy_kwargs={"num_cells": []},
    verbose=False,
)
tr.step()  # warm
c0 = time.process_time()
tr.step()
print("one step cpu", time.process_time() - c0)
pr = cProfile.Profile()
pr.enable()
m = tr.step()
pr.disable()
print("env_steps", m["env_steps"].reshape(4, -1)[:, 0])
s = io.StringIO()
ps = pstats.Stats(pr, stream=s).sort_stats("cumulative")
ps.print_stats(45)
print(s.getvalue()[:12000])
s = io.StringIO()
ps = pstats.Stats(pr, stream=s).sort_stats("tottime")
ps.print_stats(30)
print(s.getvalue()[:8000])
