"""What acting costs, full vs sample-only (issue 12, "where the time goes").

    python benchmarks/acting_cost.py            # ~3-4 minutes on a 2-core CPU
    python benchmarks/acting_cost.py --quick    # < 60 s

One process, one torch thread (``torch.set_num_threads(1)``, chosen on purpose: the
tensors are small). CPU time (``time.process_time``) throughout. Measured, as ratios
sample-only / full:

1. **Acting per step** (``policy(td)`` on the env's reset tensordict, ``no_grad``) with
   the full path (``return_log_prob=True``, the default: action, log-prob, logits /
   loc / scale) and the sample-only path (``return_log_prob=False``: acting view, one
   draw, the action only). Two policies over the same head, generators from one seed;
   blocks of calls interleaved (full, fast, fast, full, ...), the median of the blocks'
   per-call time for each, and the median of the paired ratios. Setups: the paper's
   newsvendor pipeline (``make_newsvendor_netpg``, N=5, R=100, advantage: 2 lanes;
   coupled, and independent) and the drop-in policy on VMAS balance
   (``benchmarks/general_path.py``'s ``build_dropin("balance")``: ``make_dropin_netpg``
   defaults, R=4, ``samples_per_run=32``, a coupled tanh-squashed Gaussian MLP head).
   After the timed blocks (the same number of draws on both sides) one more call of
   each: its actions and the two generators' states are compared with ``torch.equal``.
2. **A breakdown of one acting call** (newsvendor and balance): the acting view
   (``acting_logits`` / ``acting_params``), the feature map alone, the draw, the
   log-prob the full path adds, and one ``TensorDict.set``; each the median of blocks.
3. **One full ``trainer.step()``** of the newsvendor pipeline: two trainers built
   identically, one switched to sample-only with its public attribute
   (``trainer.policy.return_log_prob = False``, nothing patched), stepped in turns
   (the order alternates). Both run the same rollouts (same seeds, same actions), so
   every pair of steps does the same work apart from acting: the paired ratio of the
   two steps' CPU time is the effect. Their metrics are compared with ``torch.equal``.
4. **Alternatives not adopted** (not bit-identical with the library's draws, so seeded
   runs would not reproduce): ``sample_categorical`` with a hand-written softmax
   (``exp`` of the max-shifted logits over their sum) instead of ``torch.softmax``, and
   the coupling plus draw in the fused engine's one-exp arithmetic
   (``exp(x^i_i) / sum_{j != i} exp(x^i_j)``, no log-sum-exp, no softmax): their speed
   on the newsvendor state and how many draws differ from the library's on the same
   uniforms (features perturbed around that state).

Output: ``benchmarks/results/acting_cost/results.json`` (not written with ``--quick``
unless ``--out`` is given). The machine's load average is recorded before and after.
"""

from __future__ import annotations

import argparse
import statistics
import time
import warnings
from pathlib import Path

import torch
from _common import ROOT, start_run, write_json  # noqa: E402

from netpg_torchrl.modules import CoupledPolicy  # noqa: E402
from netpg_torchrl.modules.coupled_categorical import (  # noqa: E402
    _gather_log_prob,
    sample_categorical,
)

OUT = ROOT / "benchmarks" / "results" / "acting_cost" / "results.json"


def cpu_per_call_us(fn, calls: int) -> float:
    t = time.process_time()
    for _ in range(calls):
        fn()
    return 1e6 * (time.process_time() - t) / calls


def median_us(fn, calls: int, blocks: int) -> float:
    fn()
    return statistics.median(cpu_per_call_us(fn, calls) for _ in range(blocks))


def twin(policy: CoupledPolicy, seed: int, return_log_prob: bool) -> CoupledPolicy:
    """A policy over ``policy``'s head with its own generator seeded ``seed``."""
    return CoupledPolicy(
        policy.head,
        observation_key=policy.observation_key,
        action_key=policy.action_key,
        group=policy.group,
        generator=torch.Generator(device=policy.copies.device).manual_seed(seed),
        return_log_prob=return_log_prob,
    )


def acting(policy: CoupledPolicy, td, calls: int, blocks: int) -> dict:
    """Section 1: full vs sample-only ``policy(td)``, interleaved blocks of ``calls``."""
    full, fast = twin(policy, 123, True), twin(policy, 123, False)
    td = td.select(policy.observation_key).clone()
    same = True

    def call_full():
        return full(td.clone(False)).get(full.action_key)

    def call_fast():
        return fast(td.clone(False)).get(fast.action_key)

    with torch.no_grad():
        call_full(), call_fast()  # warm-up: one draw each, the streams stay in step
        t_full, t_fast = [], []
        for b in range(blocks):
            order = (("full", call_full), ("fast", call_fast))
            for name, fn in order if b % 2 == 0 else order[::-1]:
                (t_full if name == "full" else t_fast).append(cpu_per_call_us(fn, calls))
        # the same number of draws from the same seed: the streams agree, and so do
        # the actions of one more call each
        same = torch.equal(call_full(), call_fast()) and torch.equal(
            full.generator.get_state(), fast.generator.get_state()
        )
    ratios = [b / a for a, b in zip(t_full, t_fast)]
    return {
        "observation_shape": list(td.get(policy.observation_key).shape),
        "calls_per_block": calls,
        "blocks": blocks,
        "full_us": statistics.median(t_full),
        "sample_only_us": statistics.median(t_fast),
        "ratio_sample_only_over_full": statistics.median(ratios),
        "ratios": ratios,
        "actions_and_streams_equal": bool(same),
    }


def round_robin_us(pieces: dict, calls: int, blocks: int) -> dict:
    """Median per-call CPU of each piece, the pieces timed in turns (rotating order)."""
    for fn in pieces.values():
        fn()
    names = list(pieces)
    times: dict = {n: [] for n in names}
    for b in range(blocks):
        k = b % len(names)
        for n in names[k:] + names[:k]:
            times[n].append(cpu_per_call_us(pieces[n], calls))
    return {f"{n}_us": statistics.median(v) for n, v in times.items()}


def breakdown(policy: CoupledPolicy, td, calls: int, blocks: int) -> dict:
    """Section 2: the pieces of one acting call, each timed alone, in turns."""
    head = policy.head
    obs = policy._observation(td)
    nr = len(head.replication_shape)
    g = torch.Generator(device=obs.device).manual_seed(0)
    full, fast = twin(policy, 0, True), twin(policy, 0, False)
    scratch = td.clone(False)
    pieces = {
        "policy_full": lambda: full(td.clone(False)),
        "policy_sample_only": lambda: fast(td.clone(False)),
        "head_act": lambda: head.act(obs, g),
        "head_sample": lambda: head.sample(obs, g),
    }
    with torch.no_grad():
        if hasattr(head, "acting_params"):  # Gaussian
            net = head.copies.get("net")
            loc, log_std = head.acting_params(obs)
            pieces.update(
                acting_view=lambda: head.acting_params(obs),
                features=lambda: head.features(net, obs, nr),
                draw_and_squash=lambda: head._pre_squash(loc, torch.exp(log_std), g, False),
                tensordict_set=lambda: scratch.set(("agents", "_scratch"), loc),
            )
        else:
            logits = head.acting_logits(obs)
            action = sample_categorical(logits, g)
            pieces.update(
                acting_view=lambda: head.acting_logits(obs),
                features=lambda: head.features(head.copies, obs, nr),
                draw=lambda: sample_categorical(logits, g),
                log_prob=lambda: _gather_log_prob(logits, action),
                tensordict_set=lambda: scratch.set(("agents", "_scratch"), logits),
            )
        return round_robin_us(pieces, calls, blocks)


def trainer_steps(build, pairs: int) -> dict:
    """Section 3: ``trainer.step()`` CPU, full vs sample-only acting, paired by iteration."""
    full, fast = build(), build()
    fast.policy.return_log_prob = False  # the public attribute: nothing patched
    full.step(), fast.step()  # warm-up (first-call overheads), same iteration for both
    t_full, t_fast, same = [], [], True
    for i in range(pairs):
        order = ((full, t_full), (fast, t_fast))
        metrics = {}
        for tr, times in order if i % 2 == 0 else order[::-1]:
            t = time.process_time()
            m = tr.step()
            times.append(time.process_time() - t)
            metrics[id(tr)] = m
        a, b = metrics[id(full)], metrics[id(fast)]
        same = same and all(torch.equal(a[k], b[k]) for k in a.keys(True, True))
    ratios = [b / a for a, b in zip(t_full, t_fast)]
    return {
        "pairs": pairs,
        "full_ms": 1e3 * statistics.median(t_full),
        "sample_only_ms": 1e3 * statistics.median(t_fast),
        "ratio_sample_only_over_full": statistics.median(ratios),
        "ratios": ratios,
        "metrics_bit_identical": bool(same),
    }


def handwritten_softmax_sampler(logits: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    e = (logits - logits.amax(-1, keepdim=True)).exp_()
    cdf = e.div_(e.sum(-1, keepdim=True)).cumsum(-1)
    return (cdf < u.unsqueeze(-1)).sum(-1).clamp_max(logits.shape[-1] - 1)


def library_sampler(logits: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    cdf = torch.softmax(logits, dim=-1).cumsum(-1)  # sample_categorical's arithmetic
    return (cdf < u.unsqueeze(-1)).sum(-1).clamp_max(logits.shape[-1] - 1)


def one_exp_sampler(x: torch.Tensor, u: torch.Tensor, off: torch.Tensor) -> torch.Tensor:
    """The fused engine's arithmetic from the features ``x [..., N_h, N_o, K]``: weights
    ``exp(x^i_i) / sum_{j != i} exp(x^i_j)`` (no log, no softmax), CDF scaled by ``u``.
    Valid only while the exponents stay in float range (the engine checks a span)."""
    e = x.exp()
    w = torch.diagonal(e, dim1=-3, dim2=-2).movedim(-1, -2) / (e * off).sum(-2)
    cdf = w.cumsum(-1)
    return (cdf < (u * cdf[..., -1]).unsqueeze(-1)).sum(-1).clamp_max(x.shape[-1] - 1)


def alternative_sampler(policy: CoupledPolicy, td, calls: int, blocks: int, draws: int) -> dict:
    """Section 4: samplers that are faster but not bit-identical: speed, differing draws."""
    from netpg_torchrl.functional.policy import own_coupled_logits

    head = policy.head
    obs = policy._observation(td)
    with torch.no_grad():
        x = head.features(head.copies, obs, len(head.replication_shape))
    n = x.shape[-2]
    off = (~torch.eye(n, dtype=torch.bool)).unsqueeze(-1).to(x.dtype)
    logits = own_coupled_logits(x)
    g = torch.Generator().manual_seed(0)
    u = torch.rand(logits.shape[:-1], generator=g)
    # the reference arithmetic is sample_categorical's, on the same uniforms
    u1 = torch.rand(logits.shape[:-1], generator=torch.Generator().manual_seed(5))
    lib = sample_categorical(logits, torch.Generator().manual_seed(5))
    assert torch.equal(lib, library_sampler(logits, u1))
    out = round_robin_us(
        {
            "library_draw": lambda: sample_categorical(logits, g),
            "handwritten_softmax_draw": lambda: handwritten_softmax_sampler(logits, u),
            "library_coupling_and_draw": lambda: sample_categorical(own_coupled_logits(x), g),
            "one_exp_coupling_and_draw": lambda: one_exp_sampler(x, u, off),
        },
        calls,
        blocks,
    )
    out["ratio_handwritten_over_library_draw"] = (
        out["handwritten_softmax_draw_us"] / out["library_draw_us"]
    )
    out["ratio_one_exp_over_library_coupling_and_draw"] = (
        out["one_exp_coupling_and_draw_us"] / out["library_coupling_and_draw_us"]
    )
    # differing draws on features like the policy's (random perturbations of this state)
    seen, differ_hw, differ_one = 0, 0, 0
    gen = torch.Generator().manual_seed(1)
    while seen < draws:
        xx = x + 0.5 * torch.randn(x.shape, generator=gen)
        zz = own_coupled_logits(xx)
        uu = torch.rand(zz.shape[:-1], generator=gen)
        ref = library_sampler(zz, uu)
        differ_hw += int((ref != handwritten_softmax_sampler(zz, uu)).sum())
        differ_one += int((ref != one_exp_sampler(xx, uu, off)).sum())
        seen += uu.numel()
    out.update(
        draws_compared=seen,
        draws_differing_handwritten=differ_hw,
        draws_differing_one_exp=differ_one,
    )
    return out


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="fewer repeats (< 60 s)")
    p.add_argument("--out", type=Path, default=None, help=f"JSON output (default {OUT})")
    a = p.parse_args(argv)
    q = a.quick
    t_start = time.perf_counter()
    doc = start_run(q)
    import general_path  # benchmarks/general_path.py: the setups, imported, not copied

    calls, blocks = (50, 7) if q else (200, 21)

    nv = general_path.build_newsvendor()
    nv_td = nv.collector.env.reset()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        bal = general_path.build_dropin("balance", q)
    bal_td = bal.collector.env.reset()
    from netpg_torchrl.trainers import make_newsvendor_netpg

    ind = make_newsvendor_netpg(
        n_replications=100, n_agents=5, estimator="advantage", alpha0=0.1, policy="independent"
    )
    doc["acting"] = {
        "newsvendor_pipeline": acting(nv.policy, nv_td, calls, blocks),
        "newsvendor_independent": acting(ind.policy, nv_td, calls, blocks),
        "dropin_balance": acting(bal.policy, bal_td, max(calls // 4, 10), blocks),
    }
    doc["breakdown"] = {
        "newsvendor_pipeline": breakdown(nv.policy, nv_td, calls, blocks),
        "dropin_balance": breakdown(bal.policy, bal_td, max(calls // 4, 10), blocks),
    }
    del bal
    doc["trainer_step_newsvendor"] = trainer_steps(general_path.build_newsvendor, 4 if q else 24)
    doc["alternative_sampler"] = alternative_sampler(
        nv.policy, nv_td, calls, blocks, 200_000 if q else 20_000_000
    )
    doc["wall_s"] = time.perf_counter() - t_start

    print("\n1. acting per step, CPU (medians of interleaved blocks; ratio = sample-only / full)")
    for name, r in doc["acting"].items():
        print(
            f"  {name:22s} obs {r['observation_shape']}: full {r['full_us']:7.0f} us, "
            f"sample-only {r['sample_only_us']:7.0f} us, ratio {r['ratio_sample_only_over_full']:.3f}"
            f" (actions and streams equal: {r['actions_and_streams_equal']})"
        )
    print("\n2. breakdown of one acting call, CPU us (each piece timed alone)")
    for name, r in doc["breakdown"].items():
        print(f"  {name}: " + ", ".join(f"{k[:-3]} {v:.0f}" for k, v in r.items()))
    r = doc["trainer_step_newsvendor"]
    print(
        f"\n3. newsvendor trainer.step() (N=5, R=100, advantage), {r['pairs']} paired steps: "
        f"full {r['full_ms']:.1f} ms, sample-only {r['sample_only_ms']:.1f} ms, ratio "
        f"{r['ratio_sample_only_over_full']:.3f} (metrics bit-identical: {r['metrics_bit_identical']})"
    )
    r = doc["alternative_sampler"]
    print(
        "\n4. faster samplers that are NOT bit-identical (not adopted), newsvendor, CPU us:\n"
        f"  draw with a hand-written softmax {r['handwritten_softmax_draw_us']:.0f} vs library "
        f"{r['library_draw_us']:.0f} (ratio {r['ratio_handwritten_over_library_draw']:.2f}); "
        f"{r['draws_differing_handwritten']} of {r['draws_compared']} draws differ\n"
        f"  coupling + draw, one exp (the fused engine's arithmetic) "
        f"{r['one_exp_coupling_and_draw_us']:.0f} vs library {r['library_coupling_and_draw_us']:.0f} "
        f"(ratio {r['ratio_one_exp_over_library_coupling_and_draw']:.2f}); "
        f"{r['draws_differing_one_exp']} of {r['draws_compared']} draws differ"
    )
    print(f"\nwall {doc['wall_s']:.0f} s")
    write_json(a.out if a.out is not None else (None if q else OUT), doc, indent=2)
    return doc


if __name__ == "__main__":
    main()
