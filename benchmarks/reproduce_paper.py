"""Reproduce the seed paper's Section V experiments (Figures 1-3) with the fused engine.

    python benchmarks/reproduce_paper.py                       # full: 100 replications x 2000 iterations
    python benchmarks/reproduce_paper.py --figures 1 --replications 20 --iterations 500
    python benchmarks/reproduce_paper.py --quick               # seconds; used by the test suite

Setup (Section V, "Numerical Setup"): N=5, D=1, c_o=0.3, c_s=0.1, s_i0=1, gamma=0.95,
T_f=2000, theta ~ N(0, 0.3^2), alpha_t = alpha_0 / sqrt(t).

* Figure 1: coupled (time-varying star, union connected every 5 steps) vs independent
  policies, each with the Q, advantage and TD estimators; for each of the six the best
  alpha_0 in {10, 1, 0.1} by final reward (as the paper selects).
* Figure 2: belief errors for the three estimators (time-varying star) and for the
  advantage estimator across topologies.
* Figure 3: reward and gradient norm for complete, static ring, static star,
  time-varying ring and time-varying star, with the advantage estimator and the
  alpha_0 chosen for it in Figure 1. The four extra topologies run beside Figure 1
  for each candidate alpha_0 (so nothing waits for Figure 1's selection); only the
  selected alpha_0's runs enter the figures, the others' finals are listed in
  summary.json under ``fig3_unselected_alpha0``.

Speed: all configurations share one fused engine per process
(:class:`~netpg_torchrl.fused.engine.FusedNewsvendorNetPG`: a pool of rollout
slots fed from a queue, any mix of estimators), compiled with ``torch.compile``
unless ``--no-compile``.

Step-size units: by default the gradients are the literal eq. ``eq_def_sg`` (no
``1/(1-gamma)`` factor), so that the grid alpha_0 in {10, 1, 0.1} is the paper's grid;
the library's default ``unbiased_scale=True`` multiplies by ``1/(1-gamma) = 20``, which
is the same as alpha_0 in {200, 20, 2} here (``--unbiased-scale`` runs that grid).

Curves: per-replication exponential moving average with rate 0.05, then the mean and a
95% confidence band over replications (mean +- 1.96 sd / sqrt(R)): the run layer's
``netpg_torchrl.runs.stats.ema`` and ``ci_band``, drawn by ``runs.plotting.plot_ema_band``,
as for ``examples/newsvendor_netpg.py``'s ``metrics.png``. Outputs in --out:
one PNG per figure, `metrics.csv` (per iteration and configuration: mean and CI of every
metric, raw and smoothed), `summary.json` (final values with CIs, the alpha_0 selection,
the claims table, timings).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import multiprocessing as mp
import os
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from netpg_torchrl.envs.newsvendor_math import NewsvendorParams  # noqa: E402
from netpg_torchrl.fused.engine import FusedNewsvendorNetPG, FusedRunSpec  # noqa: E402
from netpg_torchrl.graphs import graph_from_name  # noqa: E402
from netpg_torchrl.runs.plotting import plot_ema_band  # noqa: E402
from netpg_torchrl.runs.stats import EMA_RATE, ci_band, ema  # noqa: E402

ESTIMATORS = ("q", "advantage", "td")
ALPHAS = (10.0, 1.0, 0.1)
TOPOLOGIES = ("complete", "ring", "star", "tv_ring", "tv_star")
METRIC_NAMES = ("reward", "return_estimate", "grad_norm", "belief_error")
LABEL = {"q": "Q", "advantage": "Adv", "td": "TD"}
#: The game of Section V's "Numerical Setup" (N=5, D=1, c_o=0.3, c_s=0.1, s_i0=1).
GAME = NewsvendorParams(n_agents=5)
GAMMA = 0.95

#: ``band(x)``: mean and 95% CI over the last dim (replications), ``ci_band(x, dim=-1)``.
#: ``ema`` and ``ci_band`` compute in float64; the engine's metrics are float64 already
#: (tests/test_reproduce_paper.py checks), so metrics.csv and summary.json keep their bytes.
band = ci_band


def run_group(job: dict) -> dict:
    """Runs one fused engine (a mix of configurations and estimators) in this process."""
    torch.set_num_threads(1)
    specs = []
    for c in job["configs"]:
        graph = graph_from_name(c["topology"], job["n_agents"], period=5) if c["coupled"] else None
        specs.append(
            FusedRunSpec(
                c["name"],
                coupled=c["coupled"],
                alpha0=c["alpha0"],
                beta=0.5,
                graph=graph,
                estimator=c["estimator"],
            )
        )
    engine = FusedNewsvendorNetPG(
        specs,
        n_replications=job["R"],
        gamma=GAMMA,
        **dataclasses.asdict(dataclasses.replace(GAME, n_agents=job["n_agents"])),
        seed=job["seed"],
        unbiased_scale=job["unbiased_scale"],
        update_every=8,
        compile=job["compile"],
    )
    t0 = time.perf_counter()
    metrics = engine.run(job["T"])
    wall = time.perf_counter() - t0
    out = {
        c["name"]: {k: metrics[k][:, i].clone() for k in METRIC_NAMES}
        for i, c in enumerate(job["configs"])
    }
    return {
        "results": out,
        "wall_s": wall,
        "configs": len(job["configs"]),
        "estimators": sorted({c["estimator"] for c in job["configs"]}),
        "runs": engine.B,
        "slots": engine.P,
        "global_steps": engine.global_steps,
        "lane_steps": engine.lane_steps,
        "slot_steps": engine.slot_steps,
    }


def fig1_configs() -> dict[str, list[dict]]:
    groups = {}
    for est in ESTIMATORS:
        groups[est] = [
            {
                "name": f"{pol}-{est}-a{a:g}",
                "coupled": pol == "coupled",
                "alpha0": a,
                "topology": "tv_star",
                "estimator": est,
                "policy": pol,
            }
            for pol in ("coupled", "independent")
            for a in ALPHAS
        ]
    return groups


def final_value(series: torch.Tensor) -> torch.Tensor:
    """Per-replication final value: the EMA at T_f (last iteration)."""
    return ema(series)[-1]


#: expected env steps per iteration: T1 + 1 + T2 per rollout (E T1 = 19, E T2 ~ 39)
WORK = {"q": 59.0, "advantage": 99.0, "td": 139.0}


def schedule(configs: list[dict], processes: int) -> list[list[dict]]:
    """Greedy longest-first packing of configurations onto processes, by expected work
    (env steps per iteration; independent policies skip the mellowmax, about 0.6x)."""
    cost = lambda c: WORK[c["estimator"]] * (1.0 if c["coupled"] else 0.6)  # noqa: E731
    bins = [[] for _ in range(processes)]
    load = [0.0] * processes
    for c in sorted(configs, key=cost, reverse=True):
        i = load.index(min(load))
        bins[i].append(c)
        load[i] += cost(c)
    return [b for b in bins if b]


def run_jobs(jobs: list[dict]) -> list[dict]:
    if len(jobs) == 1:
        return [run_group(jobs[0])]
    ctx = mp.get_context("spawn")
    with ctx.Pool(len(jobs)) as pool:
        return pool.map(run_group, jobs)


def fig3_configs(alphas) -> list[dict]:
    """Figure 3's other topologies (advantage, coupled) for each candidate alpha_0."""
    return [
        {
            "name": f"coupled-advantage-{t}-a{a:g}",
            "coupled": True,
            "alpha0": a,
            "topology": t,
            "estimator": "advantage",
            "policy": "coupled",
        }
        for a in alphas
        for t in TOPOLOGIES
        if t != "tv_star"
    ]


def summarize(results: dict, T: int) -> dict:
    summary = {}
    for name, m in results.items():
        entry = {}
        for k in METRIC_NAMES:
            f = final_value(m[k])
            mean, lo, hi = band(f)
            entry[k] = {"final_mean": float(mean), "ci_low": float(lo), "ci_high": float(hi)}
        early = min(400, T) - 1
        mean, lo, hi = band(ema(m["reward"])[early])
        entry["reward_at_400"] = {
            "mean": float(mean),
            "ci_low": float(lo),
            "ci_high": float(hi),
            "iteration": early + 1,
        }
        entry["grad_norm_mean_over_run"] = float(m["grad_norm"].mean())
        summary[name] = entry
    return summary


def claims(summary: dict, best: dict, topo_names: dict) -> list[dict]:
    rows = []
    fin = lambda n, k="reward": summary[n][k]  # noqa: E731
    for est in ("advantage", "td"):
        n = best[("coupled", est)]
        r = fin(n)
        rows.append(
            {
                "claim": f"networked {LABEL[est]} ends near the optimum 0",
                "measured": f"final reward {r['final_mean']:.4f} [{r['ci_low']:.4f}, {r['ci_high']:.4f}] ({n})",
                "holds": bool(r["final_mean"] > -0.1),
                "criterion": "final EMA reward > -0.1 (the random policy's is about -1.4)",
            }
        )
    for est in ESTIMATORS:
        c, i = fin(best[("coupled", est)]), fin(best[("independent", est)])
        rows.append(
            {
                "claim": f"networked beats independent ({LABEL[est]}) with non-overlapping 95% CIs",
                "measured": f"coupled {c['final_mean']:.4f} [{c['ci_low']:.4f}, {c['ci_high']:.4f}] vs "
                f"independent {i['final_mean']:.4f} [{i['ci_low']:.4f}, {i['ci_high']:.4f}]",
                "holds": bool(c["ci_low"] > i["ci_high"]),
                "criterion": "coupled CI lower end above independent CI upper end",
            }
        )
    for pol in ("coupled", "independent"):
        g = {est: summary[best[(pol, est)]]["grad_norm_mean_over_run"] for est in ESTIMATORS}
        rows.append(
            {
                "claim": f"the Q estimator has the largest gradient norms ({pol})",
                "measured": ", ".join(f"{LABEL[e]} {v:.3g}" for e, v in g.items())
                + " (mean over iterations and replications)",
                "holds": bool(g["q"] >= max(g["advantage"], g["td"])),
                "criterion": "mean (1/N) ‖grad‖ of Q >= Adv and TD",
            }
        )
    be = {est: fin(best[("coupled", est)], "belief_error")["final_mean"] for est in ESTIMATORS}
    be.update({f"adv/{t}": fin(n, "belief_error")["final_mean"] for t, n in topo_names.items()})
    rows.append(
        {
            "claim": "belief errors reach about 1e-2 by T_f",
            "measured": ", ".join(f"{k} {v:.2e}" for k, v in be.items()),
            "holds": bool(max(be.values()) < 0.05),
            "criterion": "every final belief error < 5e-2",
        }
    )
    if topo_names:
        finals = {t: fin(n)["final_mean"] for t, n in topo_names.items()}
        early = {t: summary[n]["reward_at_400"]["mean"] for t, n in topo_names.items()}
        spread = max(finals.values()) - min(finals.values())
        rows.append(
            {
                "claim": "all topologies end close to each other",
                "measured": ", ".join(f"{t} {v:.4f}" for t, v in finals.items())
                + f" (spread {spread:.4f})",
                "holds": bool(spread < 0.05),
                "criterion": "spread of final rewards < 0.05",
            }
        )
        others = max(v for t, v in early.items() if t != "complete")
        rows.append(
            {
                "claim": "the complete graph is ahead early",
                "measured": f"reward at t={summary[next(iter(topo_names.values()))]['reward_at_400']['iteration']}: "
                + ", ".join(f"{t} {v:.4f}" for t, v in early.items()),
                "holds": bool(early.get("complete", -1e9) >= others),
                "criterion": "complete's EMA reward at t=400 >= every other topology's",
            }
        )
    return rows


def write_csv(path: Path, results: dict) -> None:
    cols = ["config", "iteration"]
    for k in METRIC_NAMES:
        cols += [
            f"{k}_mean",
            f"{k}_ci_low",
            f"{k}_ci_high",
            f"{k}_ema_mean",
            f"{k}_ema_ci_low",
            f"{k}_ema_ci_high",
        ]
    with open(path, "w") as f:
        f.write(",".join(cols) + "\n")
        for name, m in results.items():
            stats = []
            for k in METRIC_NAMES:
                stats += [*band(m[k]), *band(ema(m[k]))]
            T = m["reward"].shape[0]
            for t in range(T):
                f.write(f"{name},{t + 1}," + ",".join(f"{s[t].item():.6g}" for s in stats) + "\n")


def plot(out: Path, results: dict, best: dict, topo_names: dict) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def curve(ax, series, label, log=False):
        plot_ema_band(ax, series, rate=EMA_RATE, label=label, lw=1.2, log=log)

    def save(fig, axes, name: str) -> str:
        for ax in axes:
            ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(out / name, dpi=120)
        plt.close(fig)
        return name

    files = []
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.2))
    for pol, tag in (("coupled", "Star"), ("independent", "Ind")):
        for est in ESTIMATORS:
            n = best[(pol, est)]
            a0 = results[n]["_alpha0"]
            curve(axes[0], results[n]["reward"], f"{tag}-{LABEL[est]} (α0={a0:g})")
            curve(axes[1], results[n]["grad_norm"], f"{tag}-{LABEL[est]}", log=True)
    axes[0].set(
        title="Average cumulative reward $\\hat R_i$ (Fig. 1 left)",
        xlabel="iteration t",
        ylabel="reward",
    )
    axes[1].set(
        title="$\\frac{1}{N}\\sum_i\\|\\hat\\nabla_i u_i\\|$ (Fig. 1 right)", xlabel="iteration t"
    )
    files.append(save(fig, axes, "figure1.png"))

    fig, axes = plt.subplots(1, 2, figsize=(12, 4.2))
    for est in ESTIMATORS:
        curve(
            axes[0], results[best[("coupled", est)]]["belief_error"], f"Star-{LABEL[est]}", log=True
        )
    for t, n in topo_names.items():
        curve(axes[1], results[n]["belief_error"], t, log=True)
    axes[0].set(title="Belief error, time-varying star (Fig. 2 left)", xlabel="iteration t")
    axes[1].set(title="Belief error, Adv, topologies (Fig. 2 right)", xlabel="iteration t")
    files.append(save(fig, axes, "figure2.png"))

    if topo_names:
        fig, axes = plt.subplots(1, 2, figsize=(12, 4.2))
        for t, n in topo_names.items():
            curve(axes[0], results[n]["reward"], t)
            curve(axes[1], results[n]["grad_norm"], t, log=True)
        axes[0].set(title="Reward by topology, Adv (Fig. 3 left)", xlabel="iteration t")
        axes[1].set(title="Gradient norm by topology (Fig. 3 right)", xlabel="iteration t")
        files.append(save(fig, axes, "figure3.png"))
    return files


def write_claims_md(doc: dict, path: Path) -> None:
    """The claims table (paper's claim, measured value, holds?) as markdown."""
    setup = doc["setup"]
    lines = [
        f"Full run: {len(doc['final'])} configurations x {setup['replications']} replications x "
        f"{setup['T_f']} iterations in {doc['wall_time_s']:.0f} s ({setup['processes']} processes). "
        f"Gradient scale: {setup.get('gradient_scale', setup.get('unbiased_scale'))}. "
        "Selected alpha_0: "
        + ", ".join(f"{k} {v:g}" for k, v in doc["selected_alpha0"].items())
        + ".",
        "",
        "| paper's claim | measured (final EMA, 95% CI over replications) | holds? | criterion |",
        "|---|---|---|---|",
    ]
    for row in doc["claims"]:
        lines.append(
            f"| {row['claim']} | {row['measured']} | {'yes' if row['holds'] else '**no**'} | {row['criterion']} |"
        )
    path.write_text("\n".join(lines) + "\n")


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument(
        "--figures",
        default="1,2,3",
        help="comma list of figures to produce (2 needs 1; 3 needs 1's alpha selection)",
    )
    p.add_argument("--replications", type=int, default=100)
    p.add_argument("--iterations", type=int, default=2000)
    p.add_argument("--processes", type=int, default=min(2, os.cpu_count() or 1))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "paper")
    p.add_argument(
        "--quick", action="store_true", help="3 replications x 20 iterations, one process"
    )
    p.add_argument(
        "--no-compile",
        action="store_true",
        help="run the engine eagerly (no torch.compile; slower, no C++ compiler needed)",
    )
    p.add_argument(
        "--table-only",
        action="store_true",
        help="rewrite claims.md from --out/summary.json and exit",
    )
    p.add_argument(
        "--unbiased-scale",
        action="store_true",
        help="multiply the gradients by 1/(1-gamma) as the library does by default; without it "
        "the literal eq. eq_def_sg is used, so that alpha_0 in {10, 1, 0.1} means what it meant "
        "in the paper (the two differ by a constant factor only)",
    )
    args = p.parse_args(argv)
    if args.quick:
        args.replications, args.iterations, args.processes = 3, 20, 1
        args.no_compile = True
    if args.table_only:
        doc = json.loads((args.out / "summary.json").read_text())
        write_claims_md(doc, args.out / "claims.md")
        return doc
    figs = {int(f) for f in args.figures.split(",") if f}
    if not figs <= {1, 2, 3}:
        p.error(f"--figures must list 1, 2 and/or 3, got {args.figures!r}")
    args.out.mkdir(parents=True, exist_ok=True)
    R, T, N = args.replications, args.iterations, GAME.n_agents
    t_start = time.perf_counter()

    # ---- one stage: Figure 1's 18 configurations, and Figure 3's other topologies for
    # every candidate alpha_0 (only the one Figure 1 selects for coupled advantage is
    # used: the same selection as running them after Figure 1, without the second wait)
    groups = fig1_configs()
    configs = [c for cfgs in groups.values() for c in cfgs]
    if 3 in figs or 2 in figs:
        configs += fig3_configs(ALPHAS)
    common = {"R": R, "T": T, "n_agents": N, "unbiased_scale": args.unbiased_scale}
    jobs = [
        {"configs": cfgs, "seed": args.seed * 100 + i, "compile": not args.no_compile, **common}
        for i, cfgs in enumerate(schedule(configs, args.processes))
    ]
    runs = run_jobs(jobs)
    alpha_of = {c["name"]: c["alpha0"] for c in configs}
    results, timings = {}, []
    for res in runs:
        results.update(res["results"])
        keys = ("configs", "estimators", "runs", "slots", "wall_s", "global_steps", "lane_steps")
        timings.append({k: res[k] for k in keys + ("slot_steps",)})
    for n in results:
        results[n]["_alpha0"] = alpha_of[n]
    best = {}
    for pol in ("coupled", "independent"):
        for est in ESTIMATORS:
            cands = [c["name"] for c in groups[est] if c["policy"] == pol]
            best[(pol, est)] = max(
                cands, key=lambda n: float(final_value(results[n]["reward"]).mean())
            )

    # ---- Figure 3: the topologies at Figure 1's alpha_0 for coupled advantage
    topo_names, unselected = {}, {}
    if 3 in figs or 2 in figs:
        a0 = alpha_of[best[("coupled", "advantage")]]
        for c in fig3_configs(ALPHAS):
            if c["alpha0"] == a0:
                topo_names[c["topology"]] = c["name"]
            else:
                unselected[c["name"]] = results.pop(c["name"])
        topo_names["tv_star"] = best[("coupled", "advantage")]
        topo_names = {t: topo_names[t] for t in TOPOLOGIES}
    wall = time.perf_counter() - t_start

    summary = summarize({n: m for n, m in results.items()}, T)
    table = claims(summary, best, topo_names)
    write_csv(
        args.out / "metrics.csv",
        {n: {k: v for k, v in m.items() if k != "_alpha0"} for n, m in results.items()},
    )
    files = plot(args.out, results, best, topo_names)
    doc = {
        "setup": {
            "N": N,
            "D": GAME.demand,
            "c_o": GAME.opportunity_cost,
            "c_s": GAME.inventory_cost,
            "s_i0": GAME.initial_inventory,
            "gamma": GAMMA,
            "T_f": T,
            "replications": R,
            "init_std": 0.3,
            "alphas": list(ALPHAS),
            "beta": 0.5,
            "belief_init": "independent N(0, 0.3^2) draws",
            "gradient_scale": "1/(1-gamma) (unbiased)"
            if args.unbiased_scale
            else "1: literal eq_def_sg, the paper's units for alpha_0",
            "seed": args.seed,
            "processes": args.processes,
        },
        "selected_alpha0": {f"{pol}-{est}": alpha_of[n] for (pol, est), n in best.items()},
        "best_configs": {f"{pol}-{est}": n for (pol, est), n in best.items()},
        "final": summary,
        "claims": table,
        "wall_time_s": wall,
        "engines": timings,
        "fig3_unselected_alpha0": {
            n: {k: summarize({n: m}, T)[n][k]["final_mean"] for k in ("reward", "belief_error")}
            for n, m in unselected.items()
        },
        "files": files + ["metrics.csv", "claims.md"],
    }
    with open(args.out / "summary.json", "w") as f:
        json.dump(doc, f, indent=2)
    write_claims_md(doc, args.out / "claims.md")
    print(
        f"reproduction: {len(results)} configurations x {R} replications x {T} iterations in {wall:.1f} s"
    )
    for row in table:
        print(f"  [{'yes' if row['holds'] else 'NO '}] {row['claim']}: {row['measured']}")
    print(f"wrote {', '.join(doc['files'])} and summary.json to {args.out}")
    return doc


if __name__ == "__main__":
    main()
