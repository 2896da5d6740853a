"""Large N: dense vs sparse consensus (eq. ``eq_local_update``), time and peak memory.

    .venv/bin/python benchmarks/consensus_scaling.py            # full run, a few minutes
    .venv/bin/python benchmarks/consensus_scaling.py --quick    # N = 5, 10, 20: seconds

Three measurements, all on one CPU thread, dense and sparse interleaved in the same
process (``ratio = dense time / sparse time``, > 1: sparse faster):

* ``torchrl``: :class:`~netpg_torchrl.transforms.ConsensusTransform` ``.mix_`` (in place,
  as :class:`~netpg_torchrl.trainers.NetPGTrainer` calls it) on the copies of a
  ``make_coupled_policy`` MLP head (newsvendor specs, ``--cells`` hidden units);
* ``fused``: :func:`~netpg_torchrl.transforms.consensus_mix` called as
  ``netpg_torchrl.fused.kernels.update_math`` calls it (copies ``[N, N, K, 2, F]``
  permuted to ``[F, N, N, K, 2]``, ``K = N``, float32, per-run weights ``[F, N, N]``)
  against :func:`~netpg_torchrl.transforms.consensus_mix_sparse` with the runs'
  neighbour tables ``[F, N, D]`` (built once per step of the period, as the engine
  builds its weight table);
* ``end_to_end``: one ``NetPGTrainer.step()`` of ``make_newsvendor_netpg`` at large N
  on a ring with the transform forced dense vs sparse.

Time: median over ``--repeats`` of one consensus step (the time-varying graphs cycle
through their period). Peak memory: the rise of the process's peak resident set
(``VmHWM`` in ``/proc/self/status``, reset before each call by writing ``5`` to
``/proc/self/clear_refs``) during one call, with glibc's mmap threshold fixed at
64 KiB so that freed temporaries go back to the OS and each call's peak is its own.
``tracemalloc`` cannot see torch's C++ allocations, and ``getrusage``'s ``ru_maxrss``
only ever grows, so neither separates the two forms in one process.

The machine may be shared: the ratios are taken in one process with the two forms
interleaved, so contention slows both; absolute times are noisier than the ratios.
"""

from __future__ import annotations

import argparse
import ctypes
import gc
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from netpg_torchrl.graphs import graph_from_name, neighbor_table, weights_from_name  # noqa: E402
from netpg_torchrl.transforms import (  # noqa: E402
    ConsensusTransform,
    consensus_mix,
    consensus_mix_sparse,
    prefer_sparse,
)
from netpg_torchrl.transforms.consensus import SPARSE_MIN_RATIO  # noqa: E402

OUT = Path(__file__).resolve().parent / "results" / "consensus_scaling"


def _fix_malloc() -> bool:
    """Fixed mmap threshold (no dynamic raise): freed large blocks leave the RSS."""
    try:
        return bool(ctypes.CDLL("libc.so.6").mallopt(-3, 1 << 16))  # M_MMAP_THRESHOLD
    except OSError:
        return False


def _status(key: str) -> int:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith(key):
                return int(line.split()[1]) * 1024
    raise KeyError(key)


def peak_bytes(fn) -> int:
    """Rise of the peak RSS during ``fn()`` (bytes)."""
    gc.collect()
    with open("/proc/self/clear_refs", "w") as fh:
        fh.write("5")
    base = _status("VmRSS:")
    fn()
    return _status("VmHWM:") - base


def interleaved(fns: dict, repeats: int) -> dict:
    """Median seconds of each callable, timed in turn ``repeats`` times (after a warm-up).

    Calls slower than 0.5 s in the warm-up get 3 repeats (keeps the run to minutes).
    """
    t0 = time.perf_counter()
    for f in fns.values():
        f()
    if time.perf_counter() - t0 > 0.5 * len(fns):
        repeats = min(repeats, 3)
    times = {k: [] for k in fns}
    for _ in range(repeats):
        for k, f in fns.items():
            t0 = time.perf_counter()
            f()
            times[k].append(time.perf_counter() - t0)
    return {k: statistics.median(v) for k, v in times.items()}


def _degree(graph, rule, period: int) -> int:
    adj = graph.adjacency(torch.arange(period))
    return neighbor_table(weights_from_name(rule)(adj)).degree


def bench_torchrl(n: int, topology: str, *, reps: int, cells: int, repeats: int) -> dict:
    from netpg_torchrl.envs import NewsvendorEnv
    from netpg_torchrl.modules import make_coupled_policy

    env = NewsvendorEnv(n_agents=n, batch_size=[reps, 1], seed=0)
    policy = make_coupled_policy(
        env, n_replications=reps, num_cells=(cells,), generator=torch.Generator().manual_seed(0)
    )
    copies = policy.copies
    graph = graph_from_name(topology, n)
    forms = {
        m: ConsensusTransform(graph, mixing=m, check_finite=False) for m in ("dense", "sparse")
    }
    period = graph.period or 1
    state = {"t": 0}

    def step(mode: str):
        def run():
            forms[mode].mix_(copies, step=state["t"] % period)
            if mode == "sparse":
                state["t"] += 1

        return run

    n_params = sum(x[(0,) * 3].numel() for x in copies.values(True, True))
    times = interleaved({m: step(m) for m in forms}, repeats)
    mem = {m: peak_bytes(step(m)) for m in forms}
    mem = {m: peak_bytes(step(m)) for m in forms}  # second pass: warm allocator
    return {
        "path": "torchrl",
        "n_agents": n,
        "topology": topology,
        "replications": reps,
        "params_per_copy": n_params,
        "copies_bytes": sum(x.numel() * x.element_size() for x in copies.values(True, True)),
        "degree_slots": _degree(graph, "equal", period),
        "auto_choice": "/".join(
            sorted({ConsensusTransform(graph).mixing_for(t) for t in range(period)})
        ),
        "dense_s": times["dense"],
        "sparse_s": times["sparse"],
        "ratio_dense_over_sparse": times["dense"] / times["sparse"],
        "dense_peak_bytes": mem["dense"],
        "sparse_peak_bytes": mem["sparse"],
    }


def bench_fused(n: int, topology: str, *, runs: int, repeats: int) -> dict:
    g = torch.Generator().manual_seed(0)
    k = n  # the paper's K = N actions
    theta = torch.randn(n, n, k, 2, runs, generator=g)  # the engine's [N_h, N_o, K, 2, B]
    graph = graph_from_name(topology, n)
    period = graph.period
    adj = graph.adjacency(torch.arange(period))
    w_table = weights_from_name("equal")(adj, dtype=torch.float32)  # [p, N, N]
    # Per-run weights as the engine gathers them: runs at staggered iterations.
    it = torch.arange(runs) % period
    w_runs = [w_table[(it + s) % period] for s in range(period)]  # [F, N, N] per round
    tables = [neighbor_table(w) for w in w_runs]  # [F, N, D], once per round of the period
    state = {"s": 0}

    def dense():
        w = w_runs[state["s"] % period]
        return consensus_mix(theta.permute(4, 0, 1, 2, 3), w, param_ndim=2)

    def sparse():
        tab = tables[state["s"] % period]
        state["s"] += 1
        return consensus_mix_sparse(theta.permute(4, 0, 1, 2, 3), tab, param_ndim=2)

    s = state["s"]
    torch.testing.assert_close(dense(), sparse(), rtol=1e-5, atol=1e-6)
    state["s"] = s
    times = interleaved({"dense": dense, "sparse": sparse}, repeats)
    mem = {m: peak_bytes(f) for m, f in (("dense", dense), ("sparse", sparse))}
    mem = {m: peak_bytes(f) for m, f in (("dense", dense), ("sparse", sparse))}
    return {
        "path": "fused",
        "n_agents": n,
        "topology": topology,
        "replications": runs,
        "params_per_copy": k * 2,
        "copies_bytes": theta.numel() * theta.element_size(),
        "degree_slots": max(t.degree for t in tables),
        "auto_choice": "sparse" if prefer_sparse(n, max(t.degree for t in tables)) else "dense",
        "dense_s": times["dense"],
        "sparse_s": times["sparse"],
        "ratio_dense_over_sparse": times["dense"] / times["sparse"],
        "dense_peak_bytes": mem["dense"],
        "sparse_peak_bytes": mem["sparse"],
    }


def circulant_adjacency(n: int, slots: int) -> torch.Tensor:
    """A regular graph with ``slots - 1`` neighbours per agent (``slots`` = D; odd D)."""
    adj = torch.zeros(n, n, dtype=torch.bool)
    i = torch.arange(n)
    for k in range(1, (slots - 1) // 2 + 1):
        adj[i, (i + k) % n] = True
    adj = adj | adj.mT
    adj.fill_diagonal_(False)
    return adj


def bench_crossover(n: int, slots: int, *, params: int, repeats: int) -> dict:
    """Raw dense vs sparse mix of ``[1, N, N, params]`` copies on a ``D``-regular graph."""
    g = torch.Generator().manual_seed(0)
    copies = torch.randn(1, n, n, params, generator=g)
    w = weights_from_name("equal")(circulant_adjacency(n, slots))
    table = neighbor_table(w)
    assert table.degree == slots
    times = interleaved(
        {
            "dense": lambda: consensus_mix(copies, w, param_ndim=1),
            "sparse": lambda: consensus_mix_sparse(copies, table, param_ndim=1),
        },
        repeats,
    )
    return {
        "path": "crossover",
        "n_agents": n,
        "degree_slots": slots,
        "params_per_copy": params,
        "n_over_d": n / slots,
        "auto_choice": "sparse" if prefer_sparse(n, slots) else "dense",
        "dense_s": times["dense"],
        "sparse_s": times["sparse"],
        "ratio_dense_over_sparse": times["dense"] / times["sparse"],
    }


def bench_end_to_end(n: int, *, reps: int, steps: int) -> dict:
    from netpg_torchrl.trainers import make_newsvendor_netpg

    out = {"path": "end_to_end", "n_agents": n, "topology": "ring", "replications": reps}
    trainers = {}
    for mode in ("dense", "sparse"):
        tr = make_newsvendor_netpg(n_agents=n, n_replications=reps, topology="ring", seed=0)
        tr.consensus.mixing = mode
        tr.step()  # warm-up
        trainers[mode] = tr
    times = {m: [] for m in trainers}
    cons = {m: [] for m in trainers}
    for _ in range(steps):
        for m, tr in trainers.items():
            t0 = time.perf_counter()
            tr.step()
            times[m].append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            tr.consensus.mix(tr.copies.data, step=0)
            cons[m].append(time.perf_counter() - t0)
    for m in trainers:
        out[f"{m}_step_s"] = statistics.median(times[m])
        out[f"{m}_consensus_s"] = statistics.median(cons[m])
    out["ratio_dense_over_sparse"] = out["dense_step_s"] / out["sparse_step_s"]
    same = all(
        torch.equal(a, b)
        for a, b in zip(
            trainers["dense"].copies.values(True, True),
            trainers["sparse"].copies.values(True, True),
        )
    )
    diff = max(
        float((a - b).detach().abs().max())
        for a, b in zip(
            trainers["dense"].copies.values(True, True),
            trainers["sparse"].copies.values(True, True),
        )
    )
    out["copies_bit_identical_after_run"] = same
    out["copies_max_abs_diff_after_run"] = diff
    return out


def plot(rows: list[dict], crossover: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 4 if crossover else 3, figsize=(20 if crossover else 15, 4.6))
    styles = {"ring": ("o", "-"), "tv_star": ("s", "--"), "tv_ring": ("^", ":")}
    forms = (("dense", "C0"), ("sparse", "C3"))
    for ax, path_name in zip(axes[:2], ("torchrl", "fused")):
        for topo, (marker, ls) in styles.items():
            sel = [r for r in rows if r["path"] == path_name and r["topology"] == topo]
            ns = [r["n_agents"] for r in sel]
            for form, color in forms if sel else ():
                ys = [r[f"{form}_s"] * 1e3 for r in sel]
                ax.plot(ns, ys, ls, marker=marker, color=color, label=f"{form}, {topo}")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("agents N")
        ax.set_ylabel("time per consensus step [ms]")
        ax.set_title(f"{path_name} path: dense vs sparse")
        ax.legend(fontsize=8, loc="upper left")
        ax.grid(True, which="both", alpha=0.3)
    ax = axes[2]
    for path_name, color in (("torchrl", "C0"), ("fused", "C1")):
        sel = [r for r in rows if r["path"] == path_name and r["topology"] == "ring"]
        # A rise below a page, or served from reused heap, reads 0: not drawable in log.
        big = [r for r in sel if r["dense_peak_bytes"] > 0 and r["sparse_peak_bytes"] > 0]
        ns = [r["n_agents"] for r in big]
        for form, ls in (("dense", "-o"), ("sparse", "--s")):
            ys = [r[f"{form}_peak_bytes"] / 2**20 for r in big]
            ax.plot(ns, ys, ls, color=color, label=f"{form}, {path_name}")
        ys = [r["copies_bytes"] / 2**20 for r in sel]
        ax.plot([r["n_agents"] for r in sel], ys, ":", color=color, label=f"copies, {path_name}")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("agents N")
    ax.set_ylabel("peak RSS rise during one step [MiB]")
    ax.set_title("peak memory, ring (0 below N = 20 not drawn)")
    ax.legend(fontsize=8, loc="upper left")
    ax.grid(True, which="both", alpha=0.3)
    if crossover:
        ax = axes[3]
        for slots, marker in ((3, "o"), (5, "s"), (9, "^")):
            sel = [r for r in crossover if r["degree_slots"] == slots]
            xs = [r["n_over_d"] for r in sel]
            ax.plot(
                xs, [r["ratio_dense_over_sparse"] for r in sel], "-" + marker, label=f"D = {slots}"
            )
        ax.axhline(1.0, color="k", lw=0.8)
        rule = f"auto rule N = {SPARSE_MIN_RATIO} D"
        ax.axvline(SPARSE_MIN_RATIO, color="grey", ls=":", label=rule)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("N / D")
        ax.set_ylabel("dense time / sparse time (>1: sparse faster)")
        ax.set_title("crossover, copies [1, N, N, 64]")
        ax.legend(fontsize=8, loc="upper left")
        ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="N = 5, 10, 20 only, no end-to-end")
    parser.add_argument("--ns", type=int, nargs="+", default=[5, 10, 20, 50, 100])
    parser.add_argument("--topologies", nargs="+", default=["ring", "tv_star"])
    parser.add_argument("--reps", type=int, default=2, help="replications, TorchRL path")
    parser.add_argument("--runs", type=int, default=8, help="runs F, fused path")
    parser.add_argument("--cells", type=int, default=8, help="MLP hidden units")
    parser.add_argument("--repeats", type=int, default=9)
    parser.add_argument("--e2e-n", type=int, default=100)
    parser.add_argument("--e2e-reps", type=int, default=2)
    parser.add_argument("--e2e-steps", type=int, default=2)
    parser.add_argument("--crossover-params", type=int, default=64, help="P per copy")
    parser.add_argument("--out", type=Path, default=OUT)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    fixed = _fix_malloc()
    ns = [n for n in args.ns if n <= 20] if args.quick else args.ns
    rows = []
    t_start = time.perf_counter()
    for n in ns:
        for topo in args.topologies:
            for fn, kw in (
                (bench_torchrl, {"reps": args.reps, "cells": args.cells}),
                (bench_fused, {"runs": args.runs}),
            ):
                row = fn(n, topo, repeats=args.repeats, **kw)
                rows.append(row)
                print(
                    f"{row['path']:8s} N={n:3d} {topo:8s} D={row['degree_slots']:3d} "
                    f"dense {row['dense_s'] * 1e3:8.2f} ms  sparse {row['sparse_s'] * 1e3:8.2f} ms  "
                    f"ratio {row['ratio_dense_over_sparse']:5.2f}  peak MiB dense "
                    f"{row['dense_peak_bytes'] / 2**20:7.1f} sparse {row['sparse_peak_bytes'] / 2**20:7.1f}"
                    f"  (copies {row['copies_bytes'] / 2**20:.1f}; auto: {row['auto_choice']})",
                    flush=True,
                )
    crossover = []
    if not args.quick:
        for slots in (3, 5, 9):
            for n in (25, 50, 100, 200, 400, 800):
                if n < 3 * slots or (n > 400 and slots > 3):  # N = 800: ring only (time)
                    continue
                row = bench_crossover(n, slots, params=args.crossover_params, repeats=5)
                crossover.append(row)
                print(
                    f"crossover N={n:3d} D={slots} N/D={n / slots:6.1f} dense "
                    f"{row['dense_s'] * 1e3:8.2f} ms sparse {row['sparse_s'] * 1e3:8.2f} ms "
                    f"ratio {row['ratio_dense_over_sparse']:5.2f} (auto: {row['auto_choice']})",
                    flush=True,
                )
    e2e = None
    if not args.quick:
        e2e = bench_end_to_end(args.e2e_n, reps=args.e2e_reps, steps=args.e2e_steps)
        print("end-to-end", json.dumps(e2e), flush=True)
    elapsed = time.perf_counter() - t_start
    try:
        load = os.getloadavg()
    except OSError:
        load = None
    result = {
        "command": "python benchmarks/consensus_scaling.py" + (" --quick" if args.quick else ""),
        "args": {k: str(v) for k, v in vars(args).items()},
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "machine": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "loadavg_at_end": load,
        "malloc_threshold_fixed": fixed,
        "elapsed_s": elapsed,
        "rows": rows,
        "crossover": crossover,
        "end_to_end": e2e,
    }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.json").write_text(json.dumps(result, indent=2))
    plot(rows, crossover, args.out / "consensus_scaling.png")
    print(f"wrote {args.out / 'results.json'} and consensus_scaling.png ({elapsed:.0f} s)")


if __name__ == "__main__":
    main()
