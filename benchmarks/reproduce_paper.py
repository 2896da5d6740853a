"""Reproduce the seed paper's Section V experiments (Figures 1-3) with the fused engine.

    python benchmarks/reproduce_paper.py                       # full: 100 replications x 2000 iterations
    python benchmarks/reproduce_paper.py --figures 1 --replications 20 --iterations 500
    python benchmarks/reproduce_paper.py --quick               # seconds; used by the test suite
    python benchmarks/reproduce_paper.py --replot              # redraw figures + claims from --out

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

Jobs: the configurations are packed onto ``--processes`` jobs (:func:`schedule`), run by
:mod:`netpg_torchrl.sweeps.runners` (the bookkeeping the sweeps use): on Ray when it is
installed (``pip install 'netpg-torchrl[sweep]'``; a local Ray of ``--processes`` CPUs, or
``--address`` for a running cluster), on a local process pool with ``--local`` (or
without Ray), in this process when there is one job (``--quick``). Every job seeds its
own engine (``--seed * 100 + job``), so the outputs are the same on every route.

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
``netpg_torchrl.runs.stats.ema`` and ``ci_band``, as written to `metrics.csv`. On log
axes (gradient norm, belief error) the band is recomputed on the log scale
(``runs.stats.log_scale_band``: mean * exp(+-1.96 se / mean), the delta method for
log(mean)), so that it stays positive; a symmetric band of the heavy-tailed belief
error went below 0 and off the axis.

Two readings of the captions' "average cumulative reward R_i (eq_r_info_1)": Q-hat
(``reward``, the discounted reward from s_T1), whose rise is the evidence of learning,
and the estimator's own R_i (``return_estimate``: Q-hat, A-hat = Q-hat - V-hat, or the TD
error), whose mean is ~0 for Adv and TD under on-policy actions for *any* policy.
Figures 1 and 3 plot both (Q-hat in the top row, R_i in the bottom row) and the
claims table has a row per reading. Figure 3 adds a panel zoomed on the last 1000
iterations. Names: "TV star" / "TV ring" are the time-varying graphs, "star" / "ring"
the static ones, "Ind" the independent policies.

The figures are drawn from `metrics.csv` and `summary.json` only (:func:`redraw`): the
full run writes those two and then draws exactly what ``--replot`` draws from the
committed files. Outputs in --out: one PNG per figure, `metrics.csv` (per iteration and
configuration: mean and CI of every metric, raw and smoothed), `summary.json` (final
values with CIs, the alpha_0 selection, the claims table, timings), `claims.md`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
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
from netpg_torchrl.runs.plotting import plot_band  # noqa: E402
from netpg_torchrl.runs.stats import EMA_RATE, ci_band, ema  # noqa: E402
from netpg_torchrl.sweeps.runners import LocalRunner, make_runner, run_calls  # noqa: E402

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


def run_jobs(jobs: list[dict], runner=None) -> list[dict]:
    """:func:`run_group` of every job, in order: one job in this process, several on
    ``runner`` (:mod:`netpg_torchrl.sweeps.runners`: Ray, or the local pool; default the
    local pool of ``len(jobs)`` processes). Each job seeds its own engine, so the numbers
    do not depend on where it runs."""
    if len(jobs) == 1:
        return [run_group(jobs[0])]
    return run_calls(run_group, [(j,) for j in jobs], runner or LocalRunner(len(jobs)))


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


#: Names on the figures: "TV star" is the time-varying star, "star" the static one.
POLICY_TAG = {"coupled": "TV star", "independent": "Ind"}
TOPO_LABEL = {
    "complete": "complete",
    "ring": "ring",
    "star": "star",
    "tv_ring": "TV ring",
    "tv_star": "TV star",
}
#: The two readings of the captions' "average cumulative reward R_i (eq_r_info_1)".
READING_Q = "Q̂ (`reward`): evidence of learning"
READING_EST = "estimate R̂_i (`return_estimate`): ~0 for any policy, by construction"
NO_READING = "–"
#: What the return estimate R̂_i of each estimator is (appendix "Estimating the Gradient").
ESTIMATE_NAME = {"q": "Q̂_i", "advantage": "Â_i = Q̂_i − V̂_i", "td": "TD_i = r + γV̂' − V̂"}


def _ci(r: dict) -> str:
    return f"{r['final_mean']:.4f} [{r['ci_low']:.4f}, {r['ci_high']:.4f}]"


def claims(summary: dict, best: dict, topo_names: dict) -> list[dict]:
    """The claims table: the paper's claim, the measured value, whether it holds, the criterion.

    "Near 0" has two readings, one row each (``reading``): the curves the reproduction
    plots, Q̂ (``reward``), whose rise is the evidence of learning; and the captions'
    literal R̂_i, the estimator's own value (``return_estimate``), which for Adv and TD
    has mean ~0 under on-policy actions for any policy (``E_a[Q(s,a)] = V(s)``), so it
    ends near 0 whether or not anything was learned (the alpha_0 = 0.1 and independent
    runs, which do not learn, are listed beside it to show that).
    """
    rows = []
    fin = lambda n, k="reward": summary[n][k]  # noqa: E731
    for est in ("advantage", "td"):
        n = best[("coupled", est)]
        r = fin(n)
        rows.append(
            {
                "claim": f"networked {LABEL[est]} ends near the optimum 0 (Q̂)",
                "reading": READING_Q,
                "measured": f"final Q̂ {_ci(r)} ({n})",
                "holds": bool(r["final_mean"] > -0.1),
                "criterion": "final EMA Q̂ > -0.1 (the random policy's is about -1.4)",
            }
        )
        e = fin(n, "return_estimate")
        idle = [f"coupled-{est}-a{min(ALPHAS):g}", best[("independent", est)]]
        others = [
            f"{m} {fin(m, 'return_estimate')['final_mean']:.4f} (its Q̂ {fin(m)['final_mean']:.2f})"
            for m in idle
            if m in summary and m != n
        ]
        rows.append(
            {
                "claim": f"networked {LABEL[est]} ends near 0 (read literally: its estimate "
                f"R̂_i = {ESTIMATE_NAME[est]})",
                "reading": READING_EST,
                "measured": f"final R̂_i {_ci(e)} ({n}); runs that learn little are as close: "
                + ", ".join(others),
                "holds": bool(abs(e["final_mean"]) < 0.1),
                "criterion": "abs(final EMA R̂_i) < 0.1; true of any policy (the mean of an "
                "advantage or TD estimate under on-policy actions is 0), so not evidence of "
                "learning",
            }
        )
    for est in ESTIMATORS:
        c, i = fin(best[("coupled", est)]), fin(best[("independent", est)])
        rows.append(
            {
                "claim": f"networked beats independent ({LABEL[est]}) with non-overlapping 95% CIs",
                "reading": READING_Q,
                "measured": f"coupled {_ci(c)} vs independent {_ci(i)}",
                "holds": bool(c["ci_low"] > i["ci_high"]),
                "criterion": "coupled CI lower end above independent CI upper end (final EMA Q̂)",
            }
        )
    for pol in ("coupled", "independent"):
        g = {est: summary[best[(pol, est)]]["grad_norm_mean_over_run"] for est in ESTIMATORS}
        rows.append(
            {
                "claim": f"the Q estimator has the largest gradient norms ({POLICY_TAG[pol]})",
                "reading": NO_READING,
                "measured": ", ".join(f"{LABEL[e]} {v:.3g}" for e, v in g.items())
                + " (mean over iterations and replications)",
                "holds": bool(g["q"] >= max(g["advantage"], g["td"])),
                "criterion": "mean (1/N) ‖grad‖ of Q >= Adv and TD",
            }
        )
    be = {
        f"TV star-{LABEL[est]}": fin(best[("coupled", est)], "belief_error")["final_mean"]
        for est in ESTIMATORS
    }
    be.update(
        {
            f"Adv/{TOPO_LABEL[t]}": fin(n, "belief_error")["final_mean"]
            for t, n in topo_names.items()
        }
    )
    rows.append(
        {
            "claim": "belief errors reach about 1e-2 by T_f",
            "reading": NO_READING,
            "measured": ", ".join(f"{k} {v:.2e}" for k, v in be.items()),
            "holds": bool(max(be.values()) < 0.05),
            "criterion": "every final belief error < 5e-2",
        }
    )
    if topo_names:
        label = TOPO_LABEL
        finals = {label[t]: fin(n)["final_mean"] for t, n in topo_names.items()}
        est_finals = {
            label[t]: fin(n, "return_estimate")["final_mean"] for t, n in topo_names.items()
        }
        early = {label[t]: summary[n]["reward_at_400"]["mean"] for t, n in topo_names.items()}
        spread = max(finals.values()) - min(finals.values())
        rows.append(
            {
                "claim": "all topologies end close to the optimum 0 (Q̂)",
                "reading": READING_Q,
                "measured": ", ".join(f"{t} {v:.4f}" for t, v in finals.items()),
                "holds": bool(min(finals.values()) > -0.1),
                "criterion": "every topology's final EMA Q̂ > -0.1",
            }
        )
        rows.append(
            {
                "claim": "all topologies end close to 0 (read literally: the Adv estimate R̂_i = Â_i)",
                "reading": READING_EST,
                "measured": ", ".join(f"{t} {v:.4f}" for t, v in est_finals.items()),
                "holds": bool(max(abs(v) for v in est_finals.values()) < 0.1),
                "criterion": "every topology's abs(final EMA Â_i) < 0.1; true of any policy, so "
                "not evidence of learning",
            }
        )
        rows.append(
            {
                "claim": "all topologies end close to each other",
                "reading": READING_Q,
                "measured": ", ".join(f"{t} {v:.4f}" for t, v in finals.items())
                + f" (spread {spread:.4f})",
                "holds": bool(spread < 0.05),
                "criterion": "spread of final EMA Q̂ < 0.05",
            }
        )
        others = max(v for t, v in early.items() if t != "complete")
        rows.append(
            {
                "claim": "the complete graph is ahead early",
                "reading": READING_Q,
                "measured": f"Q̂ at t={summary[next(iter(topo_names.values()))]['reward_at_400']['iteration']}: "
                + ", ".join(f"{t} {v:.4f}" for t, v in early.items()),
                "holds": bool(early.get("complete", -1e9) >= others),
                "criterion": "complete's EMA Q̂ at t=400 >= every other topology's",
            }
        )
    return rows


def topology_configs(summary: dict, best: dict) -> dict[str, str]:
    """``{topology: configuration}`` of Figure 3 (Figure 1's alpha_0 for coupled
    advantage), from ``summary["final"]``'s names; ``{}`` where they did not run."""
    tv_star = best[("coupled", "advantage")]
    a0 = tv_star.rsplit("-a", 1)[1]
    names = {t: f"coupled-advantage-{t}-a{a0}" for t in TOPOLOGIES if t != "tv_star"}
    if not all(n in summary for n in names.values()):
        return {}
    names["tv_star"] = tv_star
    return {t: names[t] for t in TOPOLOGIES}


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


def read_csv(path: Path) -> dict[str, dict[str, torch.Tensor]]:
    """``metrics.csv`` back as ``{config: {column: float64 tensor over iterations}}``."""
    import csv

    data: dict[str, dict[str, list[float]]] = {}
    with open(path, newline="") as f:
        for row in csv.DictReader(f):
            cols = data.setdefault(row.pop("config"), {})
            for k, v in row.items():
                cols.setdefault(k, []).append(float(v))
    return {
        n: {k: torch.tensor(v, dtype=torch.float64) for k, v in cols.items()}
        for n, cols in data.items()
    }


SERIES_COLOR = {
    (pol, est): f"C{i}"
    for i, (pol, est) in enumerate((p, e) for p in ("coupled", "independent") for e in ESTIMATORS)
}
TOPO_COLOR = {t: f"C{i}" for i, t in enumerate(TOPOLOGIES)}
#: Figure 3's zoomed panel: the last ``ZOOM`` iterations (half the run if shorter).
ZOOM = 1000
Q_LABEL = "$\\hat Q_i$: discounted reward from $s_{T_1}$"
GRAD_LABEL = "gradient norm $(1/N)\\,\\Sigma_i\\,\\|\\hat\\nabla_i u_i\\|$"
BELIEF_LABEL = "belief error, mean over $i\\neq j$ of $\\|\\theta_i-\\hat\\theta^j_i\\|$"
EST_LABEL = "$\\hat R_i$: $\\hat Q_i$ (Q), $\\hat A_i$ (Adv), $\\widehat{TD}_i$ (TD)"


#: Metric keys as they appear in metrics.csv, in typewriter type.
TT_REWARD = "$\\mathtt{reward}$"
TT_ESTIMATE = "$\\mathtt{return\\_estimate}$"


def caption(R: int, readings: bool = True) -> str:
    """The note under each figure: what the lines, the bands and the names mean."""
    import textwrap

    text = (
        f"Lines: mean over {R} replications of each replication's EMA (rate {EMA_RATE}, the "
        "paper's smoothing). Bands: 95% CI of that mean (mean ± 1.96 s.e.); on log axes the "
        "CI is computed on the log scale, mean·exp(±1.96 s.e./mean), so it stays positive. "
        "TV star / TV ring: time-varying star / ring (union connected every 5 steps); star / "
        "ring: static; Ind: independent policies."
    )
    if readings:
        text += (
            f" $\\hat Q_i$ ({TT_REWARD}) is the reading that shows learning; the estimate "
            f"$\\hat R_i$ ({TT_ESTIMATE}) of Adv and TD has mean ≈ 0 for any policy."
        )
    # never break inside $...$ (mathtext must stay on one line)
    parts = text.split("$")
    parts[1::2] = [m.replace(" ", "\0") for m in parts[1::2]]
    wrapped = textwrap.fill("$".join(parts), 190, break_on_hyphens=False, break_long_words=False)
    return wrapped.replace("\0", " ")


def figures(data: dict, doc: dict) -> dict:
    """``{file name: matplotlib Figure}`` of Figures 1-3 from ``metrics.csv``'s smoothed
    means and CIs (:func:`read_csv`) and ``summary.json``'s selection (``doc``), so that
    the full run and ``--replot`` draw the same. Figure 3 only where its topologies ran."""
    from matplotlib.figure import Figure  # no pyplot: no global backend state

    best = {tuple(k.split("-", 1)): v for k, v in doc["best_configs"].items()}
    summary = doc["final"]
    topo_names = topology_configs(summary, best)
    R = doc["setup"]["replications"]
    first = next(iter(data.values()))
    T = len(first["iteration"])

    def curve(ax, name, metric, label, color, log=False, ls="-", start=0, lw=1.2):
        d = data[name]
        sl = slice(start, T)
        band = [d[f"{metric}_ema_{s}"][sl] for s in ("mean", "ci_low", "ci_high")]
        return plot_band(
            ax, d["iteration"][sl].numpy(), *band, label=label, color=color, ls=ls, log=log, lw=lw
        )

    def finish(fig, name: str, handles=None, ncol=6, readings=True) -> None:
        for ax in fig.axes:
            ax.grid(alpha=0.3)
            ax.set_xlabel("iteration t")
        if handles:
            fig.legend(handles=handles, loc="outside upper center", ncol=ncol, fontsize=8.5)
        fig.supxlabel(caption(R, readings), fontsize=7.5, ha="left", x=0.01)
        figs[name] = fig

    def series_label(pol, est):
        a0 = doc["selected_alpha0"][f"{pol}-{est}"]
        return f"{POLICY_TAG[pol]}-{LABEL[est]} (α0={a0:g})"

    figs = {}
    fig = Figure(figsize=(13, 9.6), layout="constrained")
    axes = fig.subplots(2, 2)
    handles = []
    skip = T // 20  # the zoomed panel leaves out the first 5% (the estimates' transient)
    for pol in ("coupled", "independent"):
        for est in ESTIMATORS:
            n, c, lab = best[(pol, est)], SERIES_COLOR[(pol, est)], series_label(pol, est)
            handles.append(curve(axes[0, 0], n, "reward", lab, c))
            curve(axes[0, 1], n, "grad_norm", lab, c, log=True)
            curve(axes[1, 0], n, "return_estimate", lab, c)
            if est != "q":
                curve(axes[1, 1], n, "return_estimate", lab, c, start=skip)
    idle = f"coupled-advantage-a{min(ALPHAS):g}"
    if idle in data:
        q_idle = summary[idle]["reward"]["final_mean"]
        handles.append(
            curve(
                axes[1, 1],
                idle,
                "return_estimate",
                f"TV star-Adv, α0={min(ALPHAS):g}, learns little (final $\\hat Q_i$ {q_idle:.2f})",
                "0.35",
                ls="--",
                start=skip,
            )
        )
    axes[1, 1].axhline(0.0, color="k", lw=0.8, ls=":")
    axes[0, 0].set(
        title=f"Fig. 1 left, read as $\\hat Q_i$ ({TT_REWARD}): the evidence of learning",
        ylabel=Q_LABEL,
    )
    axes[0, 1].set(title="Fig. 1 right: gradient norm", ylabel=GRAD_LABEL)
    axes[1, 0].set(
        title=f"Fig. 1 left, read literally: each estimator's $\\hat R_i$ ({TT_ESTIMATE})",
        ylabel=EST_LABEL,
    )
    axes[1, 1].set(
        title=f"The Adv and TD estimates, t > {skip}: ≈ 0 for any policy",
        ylabel=f"$\\hat A_i$, $\\widehat{{TD}}_i$ ({TT_ESTIMATE})",
    )
    finish(fig, "figure1.png", handles, ncol=4)

    fig = Figure(figsize=(13, 5.4), layout="constrained")
    axes = fig.subplots(1, 2)
    for est in ESTIMATORS:
        n = best[("coupled", est)]
        lab = series_label("coupled", est)
        curve(axes[0], n, "belief_error", lab, SERIES_COLOR[("coupled", est)], log=True)
    for t, n in topo_names.items():
        curve(axes[1], n, "belief_error", TOPO_LABEL[t], TOPO_COLOR[t], log=True)
    axes[0].set(title="Fig. 2 left: belief error, TV star, by estimator", ylabel=BELIEF_LABEL)
    a0 = doc["selected_alpha0"]["coupled-advantage"]
    axes[1].set(
        title=f"Fig. 2 right: belief error, Adv (α0={a0:g}), by topology", ylabel=BELIEF_LABEL
    )
    for ax in axes:
        if ax.has_data():
            ax.legend(fontsize=8, loc="upper right")
    finish(fig, "figure2.png", readings=False)

    if topo_names:
        window = min(ZOOM, max(T // 2, 1))
        fig = Figure(figsize=(13, 9.6), layout="constrained")
        axes = fig.subplots(2, 2)
        handles = []
        for t, n in topo_names.items():
            handles.append(curve(axes[0, 0], n, "reward", TOPO_LABEL[t], TOPO_COLOR[t]))
            curve(axes[0, 1], n, "reward", TOPO_LABEL[t], TOPO_COLOR[t], start=T - window)
            curve(axes[1, 0], n, "return_estimate", TOPO_LABEL[t], TOPO_COLOR[t])
            curve(axes[1, 1], n, "grad_norm", TOPO_LABEL[t], TOPO_COLOR[t], log=True)
        axes[0, 0].axvspan(T - window + 1, T, color="0.93", zorder=0, lw=0)
        axes[1, 0].axhline(0.0, color="k", lw=0.8, ls=":")
        axes[0, 0].set(
            title=f"Fig. 3 left: $\\hat Q_i$ ({TT_REWARD}) by topology, Adv (α0={a0:g})",
            ylabel=Q_LABEL,
        )
        axes[0, 1].set(
            title=f"Fig. 3 left, zoomed: the last {window} iterations (shaded at left)",
            ylabel=Q_LABEL,
        )
        axes[1, 0].set(
            title=f"Fig. 3 left, read literally: the Adv estimate $\\hat A_i$ ({TT_ESTIMATE})",
            ylabel="$\\hat A_i = \\hat Q_i - \\hat V_i$",
        )
        axes[1, 1].set(title="Fig. 3 right: gradient norm by topology", ylabel=GRAD_LABEL)
        finish(fig, "figure3.png", handles, ncol=5)
    return figs


def plot(out: Path, data: dict, doc: dict) -> list[str]:
    """Writes :func:`figures` to ``out``; returns the file names."""
    figs = figures(data, doc)
    for name, fig in figs.items():
        fig.savefig(out / name, dpi=120)
    return list(figs)


def write_claims_md(doc: dict, path: Path) -> None:
    """The claims table (paper's claim, reading, measured value, holds?) as markdown."""
    setup = doc["setup"]
    lines = [
        f"Full run: {len(doc['final']) + len(doc.get('fig3_unselected_alpha0', {}))} configurations "
        f"({len(doc['final'])} in the figures) x {setup['replications']} replications x "
        f"{setup['T_f']} iterations in {doc['wall_time_s']:.0f} s of the script's clock "
        f"({setup['processes']} processes). "
        f"Gradient scale: {setup.get('gradient_scale', setup.get('unbiased_scale'))}. "
        "Selected alpha_0: "
        + ", ".join(f"{k} {v:g}" for k, v in doc["selected_alpha0"].items())
        + ".",
        "",
        "Two readings of the captions' R̂_i: Q̂ (`reward`, the discounted reward from s_T1; "
        "its rise is the evidence of learning) and the estimator's own value (`return_estimate`: "
        "Q̂ for Q, Â = Q̂ − V̂ for Adv, r + γV̂' − V̂ for TD), whose mean under on-policy actions "
        "is 0 for any policy, so that Adv and TD end near 0 whether or not they learn.",
        "",
        "| paper's claim | reading | measured (final EMA, 95% CI over replications) | holds? "
        "| criterion |",
        "|---|---|---|---|---|",
    ]
    for row in doc["claims"]:
        lines.append(
            f"| {row['claim']} | {row.get('reading', NO_READING)} | {row['measured']} | "
            f"{'yes' if row['holds'] else '**no**'} | {row['criterion']} |"
        )
    path.write_text("\n".join(lines) + "\n")


def print_claims(table: list[dict]) -> None:
    for row in table:
        print(f"  [{'yes' if row['holds'] else 'NO '}] {row['claim']}: {row['measured']}")


def redraw(out: Path, doc: dict) -> dict:
    """Claims, figures and ``claims.md`` from ``out/metrics.csv`` and ``doc`` (the contents
    of ``summary.json``, rewritten with the claims): the full run's last step and ``--replot``."""
    best = {tuple(k.split("-", 1)): v for k, v in doc["best_configs"].items()}
    doc["claims"] = claims(doc["final"], best, topology_configs(doc["final"], best))
    files = plot(out, read_csv(out / "metrics.csv"), doc)
    doc["files"] = files + ["metrics.csv", "claims.md"]
    with open(out / "summary.json", "w") as f:
        json.dump(doc, f, indent=2)
    write_claims_md(doc, out / "claims.md")
    return doc


def replot(out: Path, *, figures: bool = True) -> dict:
    """``--replot`` (``figures=False``: ``--table-only``): the committed results redrawn."""
    need = ["summary.json"] + (["metrics.csv"] if figures else [])
    missing = [n for n in need if not (out / n).is_file()]
    if missing:
        raise SystemExit(
            f"--replot needs {', '.join(missing)} in --out {out}: run the reproduction there "
            "first, or point --out at a folder that has them."
        )
    doc = json.loads((out / "summary.json").read_text())
    if figures:
        doc = redraw(out, doc)
    else:
        best = {tuple(k.split("-", 1)): v for k, v in doc["best_configs"].items()}
        doc["claims"] = claims(doc["final"], best, topology_configs(doc["final"], best))
        with open(out / "summary.json", "w") as f:
            json.dump(doc, f, indent=2)
        write_claims_md(doc, out / "claims.md")
    print_claims(doc["claims"])
    drawn = [f for f in doc["files"] if f.endswith(".png")] if figures else []
    print(
        f"rewrote {', '.join(drawn + ['claims.md', 'summary.json'])} in {out} (metrics.csv unchanged)"
    )
    return doc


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
        "--replot",
        action="store_true",
        help="redraw the figures, the claims (claims.md, summary.json's 'claims') from "
        "--out/metrics.csv and --out/summary.json, without running anything",
    )
    p.add_argument(
        "--table-only",
        action="store_true",
        help="recompute the claims (claims.md, summary.json's 'claims') from "
        "--out/summary.json and exit",
    )
    p.add_argument(
        "--unbiased-scale",
        action="store_true",
        help="multiply the gradients by 1/(1-gamma) as the library does by default; without it "
        "the literal eq. eq_def_sg is used, so that alpha_0 in {10, 1, 0.1} means what it meant "
        "in the paper (the two differ by a constant factor only)",
    )
    p.add_argument(
        "--local",
        action="store_true",
        help="run the --processes jobs on a local process pool instead of Ray (the default "
        "when ray, the 'sweep' extra, is installed)",
    )
    p.add_argument(
        "--address",
        default=None,
        help="a running Ray cluster (host:port or auto) to run the jobs on",
    )
    args = p.parse_args(argv)
    if args.quick:
        args.replications, args.iterations, args.processes = 3, 20, 1
        args.no_compile = True
    if args.replot or args.table_only:
        return replot(args.out, figures=args.replot)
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
    runner = make_runner(local=args.local, address=args.address, workers=args.processes)
    runs = run_jobs(jobs, runner)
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
    write_csv(
        args.out / "metrics.csv",
        {n: {k: v for k, v in m.items() if k != "_alpha0"} for n, m in results.items()},
    )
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
        "claims": [],  # by redraw(), from "final", as --replot does
        "wall_time_s": wall,
        "engines": timings,
        "fig3_unselected_alpha0": {
            n: {k: summarize({n: m}, T)[n][k]["final_mean"] for k in ("reward", "belief_error")}
            for n, m in unselected.items()
        },
        "files": [],  # by redraw()
    }
    # the figures and claims come from the files just written, exactly as --replot
    # draws them from the committed ones
    doc = redraw(args.out, doc)
    print(
        f"reproduction: {len(results)} configurations x {R} replications x {T} iterations in {wall:.1f} s"
    )
    print_claims(doc["claims"])
    print(f"wrote {', '.join(doc['files'])} and summary.json to {args.out}")
    return doc


if __name__ == "__main__":
    main()
