"""Speed of NetPG's general TorchRL path (issue 12): the targets side by side, and a profile.

    python benchmarks/general_path.py            # ~4-6 minutes on a 2-core CPU
    python benchmarks/general_path.py --quick    # < 1 minute (tiny iteration counts)

Everything runs in this one process on one torch thread (``torch.set_num_threads(1)``,
chosen on purpose: the tensors are small). It measures, and prints as ratios:

1. **Lane utilisation**: the fraction of the lane-steps a :class:`TwoHorizonCollector`
   computes that the estimator uses. The collector steps every lane of every sample
   until the slowest sample of the batch is done (``env_steps = steps x lanes`` per
   sample, ``steps = max over the batch``). Used lane-steps of one sample (the
   windows the estimator reads, see ``_rollout``):

   * main lane: ``t = 0 .. T1 + T2_0`` (its ``hat Q`` window; for TD at least up to
     ``T1 + 1``, where the TD lane starts): ``T1 + T2_0 + 1`` steps;
   * value lane ``l`` (advantage / TD): from its restart at ``T1 + offset_l`` to the
     end of its window, ``T2_l + 1`` steps (the steps before the restart are burn-in
     the estimator discards);

   each capped at the loop's length. ``used_fraction_valid`` counts only valid
   samples (a sample whose main lane ended before ``T1`` or that truncation cut is
   not used at all). Window ends are not shortened by termination (an upper bound on
   the steps used on envs that terminate; VMAS balance does). The idle lane-steps are
   split into the *tail* (after a sample's own last window ended: removable by
   retiring finished samples), the value lanes' *burn-in* before their restart, and
   *gaps* (a lane whose window ended while another lane of the same sample still runs).
   Measured on the paper's newsvendor pipeline (``make_newsvendor_netpg``, R=100,
   advantage), the drop-in path on VMAS balance (``make_dropin_netpg`` defaults,
   R=4, ``samples_per_run=32``) and on the PettingZoo newsvendor (R=2 x M=8).
2. **CPU per env step used by the estimator**: drop-in NetPG (``time.process_time`` of
   ``trainer.step()`` over the used lane-steps) against TorchRL IPPO's CPU per frame
   (``PPOTrainer(algorithm="ippo")`` with the comparison's ``PPOConfig``,
   ``runs/comparison``) on the same env: VMAS balance and the PettingZoo newsvendor.
   CPU per *computed* lane-step is printed too (idle lanes included). NetPG and IPPO
   iterations are interleaved (the machine is shared: its load changes the CPU time a
   step takes); each number is the median over timed iterations of (iteration CPU /
   its steps), after one untimed warm-up iteration; totals are in the JSON.
3. **TorchRL pipeline vs the synchronous reference** (N=5, R=100, advantage):
   iterations per second, with ``throughput.py``'s own ``_sync`` and
   ``_torchrl_pipeline`` (imported, not copied).
4. **Where the time goes**: one (or a few) ``trainer.step()`` per setup under a
   bucket timer (the library's methods wrapped on the instances, CPU time attributed
   to the innermost bucket, so the buckets partition the step) and under
   ``cProfile`` (top entries printed). Buckets: acting (``CoupledPolicy.forward``, its
   feature net separately), env stepping split into the native simulator step, the
   TorchRL wrapper's ``_step`` (``VmasWrapper`` / ``PettingZooWrapper``) and TorchRL's
   ``step()`` / ``TransformedEnv`` / ``SerialEnv`` around them, resets
   (``maybe_reset``) and reset-to-state (value lanes), the collector's per-step
   TensorDict work (``step_mdp``, saving ``s_T1`` with ``select`` / ``where``, the
   rest of its loop), the learned baseline (evaluate and fit), the loss forward and
   backward, the optimizer step, consensus, and the trainer's metrics. Plus
   a micro-benchmark of acting with every holder's view (``N x N`` feature
   evaluations, what ``acting_*`` computes) against one view (``N`` evaluations,
   ``true_*``).

Output: ``benchmarks/results/general_path/results.json`` (not written with ``--quick``
unless ``--out`` is given). The machine's load average is recorded before and after.
"""

from __future__ import annotations

import argparse
import cProfile
import functools
import gc
import io
import pstats
import statistics
import time
import warnings
from collections import defaultdict
from pathlib import Path

import torch
from _common import ROOT, start_run, write_json  # noqa: E402

import netpg_torchrl.collectors.two_horizon as two_horizon  # noqa: E402
import netpg_torchrl.trainers.netpg as trainer_mod  # noqa: E402

OUT = ROOT / "benchmarks" / "results" / "general_path" / "results.json"


# --------------------------------------------------------------------------- envs


def vmas_balance_fn(*, n_envs: int, seed: int):
    """VMAS balance as in the committed comparison: 4 agents, 100 steps, continuous."""
    from netpg_torchrl.runs.comparison.envs import balance_fn

    return balance_fn(100, 4)(n_envs=n_envs, seed=seed)


def pz_newsvendor_fn(*, n_envs: int, seed: int):
    """``NewsvendorParallelEnv`` (3 agents, no time limit) through ``PettingZooWrapper``."""
    from pettingzoo_netpg import make_env_fn

    return make_env_fn("newsvendor", 3, None)(n_envs=n_envs, seed=seed)


def pz_batched_fn(*, n_envs: int, seed: int):
    """The PettingZoo newsvendor ``n_envs`` times, batched as the drop-in builder does
    (``batched="auto"``: one ``PettingZooBatchedEnv``), so that IPPO and NetPG step it alike."""
    from netpg_torchrl.envs.batching import make_batched_env

    return make_batched_env(pz_newsvendor_fn, (n_envs,), seed=seed, batched="auto")


def build_dropin(env: str, quick: bool):
    from netpg_torchrl.trainers import make_dropin_netpg

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        if env == "balance":
            return make_dropin_netpg(
                vmas_balance_fn, n_replications=4, collector="sync", samples_per_run=32, seed=0,
                verbose=False,
            )  # fmt: skip
        # examples/pettingzoo_netpg.py's newsvendor settings, a small R x M
        return make_dropin_netpg(
            pz_newsvendor_fn,
            n_replications=2,
            collector="sync",  # this benchmark measures the synchronous batch
            samples_per_run=8,
            gamma=0.9,
            alpha0=0.1,
            seed=0,
            verbose=False,
        )


def build_ippo(env: str):
    from netpg_torchrl.baselines import PPOTrainer
    from netpg_torchrl.runs.comparison import ComparisonSettings, ppo_config

    s = ComparisonSettings()
    if env == "balance":
        cfg = ppo_config(s.ppo, s.balance.gamma, 0)  # the comparison's IPPO
        return PPOTrainer(vmas_balance_fn, cfg, algorithm="ippo")
    # same PPO settings, a batch of 16 sub-envs x 50 steps (the SerialEnv is slow)
    overrides = dict(s.ppo, n_envs=16, frames_per_batch=800)
    cfg = ppo_config(overrides, 0.9, 0)
    return PPOTrainer(pz_batched_fn, cfg, algorithm="ippo", group="agent")


def build_newsvendor():
    from netpg_torchrl.trainers.newsvendor import make_newsvendor_netpg

    return make_newsvendor_netpg(n_replications=100, n_agents=5, estimator="advantage", alpha0=0.1)


# --------------------------------------------------------------------------- 1. utilisation


def capture_batches(trainer) -> list:
    """Keeps every batch the trainer's collector returns (wraps the instance's ``collect``)."""
    batches = []
    orig = trainer.collector.collect

    def collect():
        b = orig()
        batches.append(b)
        return b

    trainer.collector.collect = collect
    return batches


def lane_use(batch) -> dict:
    """Computed and used lane-steps of one collected batch (``t1_draws = 1``), see the docstring."""
    t1 = batch.get("T1").to(torch.int64)  # [*R]
    t2 = batch.get("T2").to(torch.int64)  # [*R, W]
    w = t2.shape[-1]
    env_steps = batch.get("env_steps").to(torch.int64)  # [*R] = steps x W
    steps = env_steps // w
    offset = torch.tensor([0, 0, 1][:w])
    start = t1.unsqueeze(-1) + offset  # [*R, W]
    end = start + t2  # last step of each window, inclusive
    if w > 2:  # the main lane must reach s_{T1+1}, where the TD lane starts
        end[..., 0] = torch.maximum(end[..., 0], t1 + 1)
    start[..., 0] = 0  # the main lane is used from s_0
    end = torch.minimum(end, steps.unsqueeze(-1) - 1)
    used_lane = (end - start + 1).clamp_min(0)  # [*R, W]
    used = used_lane.sum(-1)
    own_end = end.max(-1).values + 1  # the sample's own loop length
    tail = (steps - own_end) * w
    burn_in = start[..., 1:].clamp(max=steps.unsqueeze(-1)).sum(-1)
    gap = env_steps - used - tail - burn_in
    valid = batch.get("valid", torch.ones_like(t1, dtype=torch.bool))
    return {
        "samples": int(t1.numel()),
        "lanes": int(w),
        "loop_steps": int(steps.max()),
        "computed": int(env_steps.sum()),
        "used": int(used.sum()),
        "used_valid": int(used[valid].sum()),
        "idle_tail": int(tail.sum()),
        "idle_burn_in": int(burn_in.sum()),
        "idle_gap": int(gap.sum()),
        "valid_fraction": float(valid.to(torch.float64).mean()),
        "mean_T1": float(t1.to(torch.float64).mean()),
        "mean_T2": float(t2.to(torch.float64).mean()),
    }


def summarize_use(batches) -> dict:
    rows = [lane_use(b) for b in batches]
    tot = {
        k: sum(r[k] for r in rows)
        for k in ("computed", "used", "used_valid", "idle_tail", "idle_burn_in", "idle_gap")
    }
    c = tot["computed"]
    return {
        "batches": len(rows),
        "samples_per_batch": rows[0]["samples"],
        "lanes": rows[0]["lanes"],
        "mean_loop_steps": sum(r["loop_steps"] for r in rows) / len(rows),
        "mean_T1": sum(r["mean_T1"] for r in rows) / len(rows),
        "mean_T2": sum(r["mean_T2"] for r in rows) / len(rows),
        "valid_fraction": sum(r["valid_fraction"] for r in rows) / len(rows),
        **tot,
        "used_fraction": tot["used"] / c,
        "used_fraction_valid": tot["used_valid"] / c,
        "idle_tail_fraction": tot["idle_tail"] / c,
        "idle_burn_in_fraction": tot["idle_burn_in"] / c,
        "idle_gap_fraction": tot["idle_gap"] / c,
    }


# --------------------------------------------------------------------------- 2. CPU per step


def time_side_by_side(netpg, batches: list, ippo, n_netpg: int, n_ippo: int) -> tuple[dict, dict]:
    """CPU per used / computed lane-step of NetPG and per frame of IPPO, iterations
    interleaved (NetPG, IPPO, NetPG, ...) so that a change in the shared machine's load
    hits both. Headline: the median over iterations of (iteration CPU / its steps), after
    one untimed warm-up iteration of each; the totals are kept too."""
    netpg.step()  # warm-up, not timed
    ippo.step()
    n_cpu, n_wall, used_it, comp_it = [], [], [], []
    i_cpu, i_wall, frames_it = [], [], []
    for k in range(max(n_netpg, n_ippo)):
        if k < n_netpg:
            n0 = len(batches)
            cpu0, wall0 = time.process_time(), time.perf_counter()
            netpg.step()
            n_cpu.append(time.process_time() - cpu0)
            n_wall.append(time.perf_counter() - wall0)
            use = summarize_use(batches[n0:])
            used_it.append(use["used"])
            comp_it.append(use["computed"])
        if k < n_ippo:
            f0 = ippo.frames
            cpu0, wall0 = time.process_time(), time.perf_counter()
            ippo.step()
            i_cpu.append(time.process_time() - cpu0)
            i_wall.append(time.perf_counter() - wall0)
            frames_it.append(ippo.frames - f0)
    cpu, used, comp = sum(n_cpu), sum(used_it), sum(comp_it)
    net = {
        "iterations": n_netpg,
        "cpu_s": cpu,
        "wall_s": sum(n_wall),
        "cpu_s_per_iteration": n_cpu,
        "computed_lane_steps": comp,
        "used_lane_steps": used,
        "cpu_us_per_used_step_total": 1e6 * cpu / used,
        "cpu_us_per_computed_step_total": 1e6 * cpu / comp,
        "cpu_us_per_used_step": statistics.median(1e6 * c / u for c, u in zip(n_cpu, used_it)),
        "cpu_us_per_computed_step": statistics.median(1e6 * c / n for c, n in zip(n_cpu, comp_it)),
        "used_fraction": used / comp,
    }
    frames = sum(frames_it)
    ip = {
        "iterations": n_ippo,
        "cpu_s": sum(i_cpu),
        "wall_s": sum(i_wall),
        "cpu_s_per_iteration": i_cpu,
        "frames": frames,
        "cpu_us_per_frame_total": 1e6 * sum(i_cpu) / frames,
        "cpu_us_per_frame": statistics.median(1e6 * c / f for c, f in zip(i_cpu, frames_it)),
        "config": {
            k: ippo.cfg.to_dict()[k]
            for k in ("frames_per_batch", "n_envs", "num_epochs", "minibatch_size", "num_cells")
        },
    }
    return net, ip


# --------------------------------------------------------------------------- 4. profile


class BucketTimer:
    """CPU time attributed to the innermost active bucket (the buckets partition the time)."""

    def __init__(self):
        self.excl: dict[str, float] = defaultdict(float)
        self.calls: dict[str, int] = defaultdict(int)
        self.stack: list[str] = []
        self.last = 0.0
        self._undo: list = []

    def _enter(self, name: str) -> None:
        now = time.process_time()
        if self.stack:
            self.excl[self.stack[-1]] += now - self.last
        self.stack.append(name)
        self.calls[name] += 1
        self.last = now

    def _exit(self) -> None:
        now = time.process_time()
        self.excl[self.stack.pop()] += now - self.last
        self.last = now

    def wrap(self, owner, attr: str, name: str, *, nest: bool = False) -> None:
        """Time ``owner.attr`` calls as ``name`` (``nest``: ``name [in <parent>]``)."""
        if owner is None or not hasattr(owner, attr):
            return
        had = attr in getattr(owner, "__dict__", {})
        orig = getattr(owner, attr)
        timer = self

        @functools.wraps(orig)  # keeps attributes others check (the LR scheduler's flag)
        def wrapped(*args, **kwargs):
            label = f"{name} [in {timer.stack[-1]}]" if nest and timer.stack else name
            timer._enter(label)
            try:
                return orig(*args, **kwargs)
            finally:
                timer._exit()

        setattr(owner, attr, wrapped)
        self._undo.append((owner, attr, orig, had))

    def _gc(self, phase: str, info: dict) -> None:
        # the cyclic collector runs inside whatever allocates: time it as its own bucket
        if phase == "start":
            self._enter(f"python: cyclic gc (generation {info.get('generation')})")
        elif self.stack and self.stack[-1].startswith("python: cyclic gc"):
            self._exit()

    def watch_gc(self) -> None:
        gc.callbacks.append(self._gc)
        self._undo.append((None, None, None, None))

    def restore(self) -> None:
        for owner, attr, orig, had in reversed(self._undo):
            if owner is None:
                gc.callbacks.remove(self._gc)
                continue
            if had:
                setattr(owner, attr, orig)
            else:
                delattr(owner, attr)
        self._undo.clear()


def _innermost(env):
    """Through TransformedEnv layers: ``(base env, sub-envs of a SerialEnv or [base])``."""
    from torchrl.envs import TransformedEnv
    from torchrl.envs.batched_envs import BatchedEnvBase

    while isinstance(env, TransformedEnv):
        env = env.base_env
    if isinstance(env, BatchedEnvBase):
        return env, list(env.__dict__.get("_envs") or [])
    return env, [env]


def instrument(trainer) -> BucketTimer:
    """Wraps the pieces of one ``NetPGTrainer.step`` on the instances (and two module globals)."""
    b = BucketTimer()
    b.watch_gc()
    col, env = trainer.collector, trainer.collector.env
    policy = trainer.policy
    b.wrap(trainer, "step", "trainer: metrics, guards, rest of step()")
    b.wrap(col, "collect", "collector: loop bookkeeping (rewards, masks, where/index_select)")
    b.wrap(two_horizon, "step_mdp", "collector: step_mdp")
    b.wrap(col, "_main_lane", "collector: save s_T1 (select / clone / where)")
    b.wrap(two_horizon, "_where", "collector: save s_T1 (select / clone / where)", nest=True)
    b.wrap(col, "_restart_value_lanes", "reset-to-state: value lanes")
    b.wrap(col, "_reset_lanes", "reset-to-state: value lanes")
    b.wrap(env, "maybe_reset", "env: maybe_reset (terminated sub-envs)")
    b.wrap(env, "reset", "env: reset", nest=True)
    b.wrap(env, "step", "env: TorchRL step() / TransformedEnv / SerialEnv")
    base, subs = _innermost(env)
    native = "env: native step (simulator / PettingZoo / NewsvendorEnv._step)"
    for sub in subs:
        inner = getattr(sub, "_env", None)
        if inner is not None and hasattr(inner, "step"):  # VMAS / PettingZoo wrappers
            b.wrap(sub, "_step", "env: TorchRL wrapper _step (VmasWrapper / PettingZooWrapper)")
            b.wrap(inner, "step", native)
        else:
            b.wrap(sub, "_step", native)
    b.wrap(policy, "forward", "acting: CoupledPolicy.forward (TensorDict get / set)")
    b.wrap(policy.head, "act", "acting: head.act (coupled logits, sampling)")
    head = policy._distribution_head()
    b.wrap(head.features, "forward", "features (policy net)", nest=True)
    if trainer.baseline is not None:
        b.wrap(trainer.baseline, "forward", "learned baseline: b(s_T1)")
    b.wrap(trainer_mod, "fit_baseline", "learned baseline: fit")
    b.wrap(trainer.loss, "forward", "loss: forward")
    b.wrap(torch.autograd, "backward", "backward", nest=True)
    b.wrap(trainer.optimizer, "step", "optimizer step + gradient scaling")
    b.wrap(trainer, "_scale_gradients", "optimizer step + gradient scaling")
    if trainer.consensus is not None:
        b.wrap(trainer.consensus, "mix_", "consensus")
    b.wrap(trainer_mod, "belief_error", "trainer: belief error metrics")
    b.wrap(trainer_mod, "belief_error_relative", "trainer: belief error metrics")
    return b


#: the issue's buckets, in print order
GROUPS = (
    "acting (policy forward)",
    "env: native step",
    "env: TorchRL wrapper / step() / SerialEnv / TransformedEnv",
    "env: resets (terminated sub-envs, rollout start)",
    "reset-to-state (value lanes)",
    "collector: per-step TensorDict work",
    "learned baseline (evaluate + fit)",
    "loss + backward",
    "optimizer step",
    "consensus",
    "trainer: metrics / rest",
    "python: cyclic gc",
)


def group_of(label: str) -> str:
    """The issue's bucket of a timer label (nested labels go by their parent)."""
    name, _, parent = label.partition(" [in ")
    if name.startswith("python: cyclic gc"):
        return GROUPS[11]
    if "learned baseline" in label:
        return GROUPS[6]
    if name.startswith("reset-to-state") or parent.startswith("reset-to-state"):
        return GROUPS[4]
    if parent.startswith("loss") or name.startswith(("loss", "backward")):
        return GROUPS[7]
    if name.startswith("acting") or parent.startswith("acting"):
        return GROUPS[0]
    if name.startswith("env: native"):
        return GROUPS[1]
    if name.startswith(("env: TorchRL wrapper", "env: TorchRL step")):
        return GROUPS[2]
    if name.startswith(("env: maybe_reset", "env: reset")):
        return GROUPS[3]
    if name.startswith("collector"):
        return GROUPS[5]
    if name.startswith("optimizer"):
        return GROUPS[8]
    if name.startswith("consensus"):
        return GROUPS[9]
    return GROUPS[10]


def bucket_profile(trainer, iters: int) -> dict:
    b = instrument(trainer)
    cpu0 = time.process_time()
    try:
        for _ in range(iters):
            trainer.step()
    finally:
        b.restore()
    total = time.process_time() - cpu0
    rows = sorted(b.excl.items(), key=lambda kv: -kv[1])
    groups = dict.fromkeys(GROUPS, 0.0)
    for k, v in rows:
        groups[group_of(k)] += v
    return {
        "iterations": iters,
        "cpu_s": total,
        "groups": {k: {"cpu_s": v, "fraction": v / total} for k, v in groups.items()},
        "buckets": [
            {"bucket": k, "cpu_s": v, "fraction": v / total, "calls": b.calls.get(k, 0)}
            for k, v in rows
        ],
    }


def cprofile_top(trainer, n: int = 15) -> dict:
    prof = cProfile.Profile(time.process_time)
    prof.enable()
    trainer.step()
    prof.disable()
    st = pstats.Stats(prof, stream=io.StringIO())
    total = max(v[3] for v in st.stats.values())  # the outermost call's cumulative time
    rows = []
    for (file, line, func), (_, nc, tt, ct, _) in st.stats.items():
        short = "/".join(Path(file).parts[-2:]) if file != "~" else "~"
        rows.append(
            {"function": f"{short}:{line}({func})", "calls": nc, "tottime": tt, "cumtime": ct}
        )
    cum = sorted(rows, key=lambda r: -r["cumtime"])
    tot = sorted(rows, key=lambda r: -r["tottime"])
    hot = [
        {**r, "fraction": r["cumtime"] / total}
        for r in cum
        if any(f in r["function"] and f"({name})" in r["function"] for f, name in HOTSPOTS)
    ]
    return {
        "total_cpu_s": total,
        "by_cumtime": cum[: 2 * n],
        "by_tottime": tot[:n],
        "hotspots": hot[:n],
    }


#: (file, function) pairs whose cumulative share of a step the profile reports: TorchRL's
#: env layers and the per-step TensorDict work (cumulative, so nested entries overlap)
HOTSPOTS = (
    ("envs/common.py", "step"),
    ("envs/common.py", "__getattr__"),
    ("envs/batched_envs.py", "_step"),
    ("transforms/transforms.py", "_step"),
    ("libs/pettingzoo.py", "_step"),
    ("libs/pettingzoo.py", "_update_action_mask"),
    ("libs/vmas.py", "_step"),
    ("environment/environment.py", "step"),
    ("data/tensor_specs.py", "__getitem__"),
    ("envs/utils.py", "step_mdp"),
    ("collectors/two_horizon.py", "_restart_value_lanes"),
    ("modules/policy.py", "forward"),
    ("envs/newsvendor.py", "_step"),
)


def acting_views(trainer, repeats: int) -> dict:
    """Acting as the library does it (every holder's view, ``N x N`` feature evaluations)
    against one view per agent (``N`` evaluations, the exact-belief view); the fastest of
    ``repeats`` calls each, in ms."""
    policy = trainer.policy
    head = policy._distribution_head()
    td = trainer.collector.env.reset()
    obs = policy._observation(td)
    every, one = (
        (head.acting_params, head.true_params)
        if hasattr(head, "acting_params")
        else (head.acting_logits, head.true_logits)
    )

    def best_ms(fn) -> float:  # the fastest of the calls: robust to the shared machine
        fn()
        times = []
        for _ in range(repeats):
            t = time.process_time()
            fn()
            times.append(time.process_time() - t)
        return 1e3 * min(times)

    with torch.no_grad():
        out = {
            "every_holder_view_ms": best_ms(lambda: every(obs)),
            "one_view_ms": best_ms(lambda: one(obs)),
            "policy_forward_ms": best_ms(lambda: policy(td)),
        }
    out["ratio_every_over_one"] = out["every_holder_view_ms"] / out["one_view_ms"]
    out["observation_shape"] = list(obs.shape)
    return out


def profile_setup(trainer, iters: int, warm_up: bool = False) -> dict:
    if warm_up:
        trainer.step()
    return {
        "buckets": bucket_profile(trainer, iters),
        "cprofile": cprofile_top(trainer),
        "acting_views": acting_views(trainer, 20),
    }


# --------------------------------------------------------------------------- printing


def print_buckets(name: str, prof: dict, top: int) -> None:
    bk = prof["buckets"]
    print(f"\n-- {name}: {bk['iterations']} step(s), {bk['cpu_s']:.2f} CPU s --")
    for r in bk["buckets"]:
        if r["fraction"] >= 0.005:
            print(f"  {100 * r['fraction']:5.1f}%  {r['cpu_s']:7.3f} s  {r['bucket']}")
    av = prof["acting_views"]
    print(
        f"  acting views (obs {av['observation_shape']}): every holder's view "
        f"{av['every_holder_view_ms']:.2f} ms vs one view {av['one_view_ms']:.2f} ms "
        f"(x{av['ratio_every_over_one']:.1f}); policy forward {av['policy_forward_ms']:.2f} ms"
    )
    cp = prof["cprofile"]
    print("  cProfile hotspots (cumulative share of the step, nested entries overlap):")
    for r in cp["hotspots"][:top]:
        print(f"    {100 * r['fraction']:5.1f}%  {r['calls']:7d}  {r['function']}")
    print(f"  cProfile top by tottime (one step, {cp['total_cpu_s']:.2f} CPU s):")
    for r in cp["by_tottime"][:top]:
        print(f"    {r['tottime']:7.3f} s  {r['calls']:7d}  {r['function']}")


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="tiny iteration counts (< 1 minute)")
    p.add_argument("--out", type=Path, default=None, help=f"JSON output (default {OUT})")
    p.add_argument("--top", type=int, default=10, help="cProfile entries printed per setup")
    a = p.parse_args(argv)
    q = a.quick
    t_start = time.perf_counter()
    doc = start_run(q)
    import throughput  # benchmarks/throughput.py: the reference's and the pipeline's timers

    # -- 3. pipeline vs sync reference (first: the least disturbed by what follows)
    iters, repeats = (2, 1) if q else (8, 3)
    pairs = []
    for _ in range(repeats):  # interleaved, so that a change in the machine's load hits both
        sync = throughput._sync(R=100, N=5, iters=iters)
        pipe = throughput._torchrl_pipeline(R=100, N=5, iters=iters)
        for r in (sync, pipe):
            r["iterations_per_s"] = r["run_iterations"] / r["wall_s"]
            r["lane_steps_per_s"] = r["lane_steps"] / r["wall_s"]
        pairs.append({"sync": sync, "torchrl_pipeline": pipe})
    ratios = [
        x["torchrl_pipeline"]["iterations_per_s"] / x["sync"]["iterations_per_s"] for x in pairs
    ]
    doc["pipeline_vs_sync"] = {
        "setup": "N=5, R=100, advantage, coupled, tv_star",
        "iterations": iters,
        "repeats": pairs,
        "sync_iterations_per_s": [x["sync"]["iterations_per_s"] for x in pairs],
        "pipeline_iterations_per_s": [x["torchrl_pipeline"]["iterations_per_s"] for x in pairs],
        "ratios": ratios,
        "ratio_iterations_per_s": sum(ratios) / len(ratios),
        "target": ">= 2 (aim 3)",
    }

    # -- newsvendor pipeline: utilisation and profile
    nv = build_newsvendor()
    nv_batches = capture_batches(nv)
    nv_prof = profile_setup(nv, 1 if q else 3, warm_up=True)
    for _ in range(0 if q else 2):
        nv.step()
    doc["utilisation"] = {"newsvendor_pipeline": summarize_use(nv_batches)}
    doc["profile"] = {"newsvendor_pipeline": nv_prof}
    del nv

    # -- drop-in NetPG vs IPPO: CPU per used env step, utilisation, profiles
    n_netpg, n_ippo = (1, 1) if q else (12, 8)
    doc["cpu_per_step"] = {}
    for env in ("balance", "pz_newsvendor"):
        tr = build_dropin(env, q)
        batches = capture_batches(tr)
        ppo = build_ippo(env)
        net, ip = time_side_by_side(tr, batches, ppo, n_netpg, n_ippo)
        ppo.collector.shutdown()
        del ppo
        prof = profile_setup(tr, 1 if q else 3)
        doc["utilisation"][f"dropin_{env}"] = summarize_use(batches)
        doc["profile"][f"dropin_{env}"] = prof
        net["settings"] = {
            "estimator": tr.estimator,
            "lanes": tr.collector.lanes,
            "batch": list(tr.collector.env.batch_size),
            "gamma": tr.collector.gamma,
        }
        tr.collector.shutdown()
        del tr, batches
        doc["cpu_per_step"][env] = {
            "netpg_dropin": net,
            "ippo": ip,
            "ratio_netpg_used_over_ippo": net["cpu_us_per_used_step"] / ip["cpu_us_per_frame"],
            "ratio_netpg_computed_over_ippo": net["cpu_us_per_computed_step"]
            / ip["cpu_us_per_frame"],
            "target": "<= 1 (per used step)",
        }

    doc["wall_s"] = time.perf_counter() - t_start

    # -- print
    pv = doc["pipeline_vs_sync"]
    print(f"\n== 3. TorchRL pipeline vs synchronous reference ({pv['setup']}) ==")
    for sy, pi, r in zip(
        pv["sync_iterations_per_s"], pv["pipeline_iterations_per_s"], pv["ratios"]
    ):
        print(f"  sync {sy:.1f} run-it/s, pipeline {pi:.1f} run-it/s: ratio {r:.2f}x")
    print(f"  mean ratio {pv['ratio_iterations_per_s']:.2f}x (target >= 2x, aim 3x)")
    print("\n== 1. lane utilisation (used / computed lane-steps; target >= 80%) ==")
    print(
        f"  {'setup':22s} {'samples':>7s} {'L':>2s} {'loop':>6s} {'T1':>5s} {'T2':>5s} "
        f"{'used':>6s} {'valid':>6s} {'tail':>6s} {'burn':>6s} {'gap':>6s}"
    )
    for name, u in doc["utilisation"].items():
        print(
            f"  {name:22s} {u['samples_per_batch']:7d} {u['lanes']:2d} {u['mean_loop_steps']:6.1f} "
            f"{u['mean_T1']:5.1f} {u['mean_T2']:5.1f} {100 * u['used_fraction']:5.1f}% "
            f"{100 * u['used_fraction_valid']:5.1f}% {100 * u['idle_tail_fraction']:5.1f}% "
            f"{100 * u['idle_burn_in_fraction']:5.1f}% {100 * u['idle_gap_fraction']:5.1f}%"
        )
    print(
        "\n== 2. CPU per env step: drop-in NetPG (per used / computed lane-step) vs IPPO (per frame) =="
    )
    print(
        f"  {'env':14s} {'NetPG us/used':>14s} {'us/computed':>12s} {'IPPO us/frame':>14s} "
        f"{'x used':>7s} {'x computed':>10s}"
    )
    for env, c in doc["cpu_per_step"].items():
        n, i = c["netpg_dropin"], c["ippo"]
        print(
            f"  {env:14s} {n['cpu_us_per_used_step']:14.1f} {n['cpu_us_per_computed_step']:12.1f} "
            f"{i['cpu_us_per_frame']:14.1f} {c['ratio_netpg_used_over_ippo']:7.2f} "
            f"{c['ratio_netpg_computed_over_ippo']:10.2f}"
        )
    print("\n== 4. where the time goes: share of one trainer.step()'s CPU time ==")
    names = list(doc["profile"])
    print(f"  {'bucket':58s} " + " ".join(f"{n[:20]:>20s}" for n in names))
    for g in GROUPS:
        fr = [doc["profile"][n]["buckets"]["groups"][g]["fraction"] for n in names]
        print(f"  {g:58s} " + " ".join(f"{100 * f:19.1f}%" for f in fr))
    ms = [
        1e3 * doc["profile"][n]["buckets"]["cpu_s"] / doc["profile"][n]["buckets"]["iterations"]
        for n in names
    ]
    print(f"  {'CPU ms per step':58s} " + " ".join(f"{m:20.0f}" for m in ms))
    for name, prof in doc["profile"].items():
        print_buckets(name, prof, a.top)
    print(f"\nwall {doc['wall_s']:.0f} s")
    write_json(a.out or (None if q else OUT), doc, indent=2, default=float)
    return doc


if __name__ == "__main__":
    main()
