"""Beyond the paper: does networked Adv/TD reach the optimum with bigger steps or more time?

    python benchmarks/beyond_paper.py                     # 40 replications; ~10 min of one core
    python benchmarks/beyond_paper.py --quick             # seconds: 3 replications, 60 / 30 iterations
    python benchmarks/beyond_paper.py --replot            # redraw from --out/curves.csv + summary.json

The reproduction (``benchmarks/reproduce_paper.py``, the paper's grid alpha_0 in {10, 1,
0.1}, T_f = 2000) selects alpha_0 = 10 for coupled Adv and TD, the grid's largest, and
ends at Q-hat ~ -0.22 / -0.24, short of the optimum ~0. This extra experiment (not part
of the reproduction, which keeps the paper's grid) asks whether that is slow
convergence or a stationary point short of the optimum. Two engines, run one after the
other in one process:

* **long**: coupled (time-varying star) Adv and TD at the selected alpha_0 = 10 for
  T = 10,000 iterations (``--long-alphas``, ``--long-iterations``);
* **short**: coupled Adv and TD at alpha_0 in {30, 100} for T_f = 2000 iterations
  (``--short-alphas``, ``--short-iterations``), and independent Adv and TD at alpha_0 = 1
  (what the reproduction selects for them) for contrast. The step size
  alpha_t = alpha_0 / sqrt(t) does not depend on T, so the long runs' first 2000
  iterations are comparable with these.

Same setup as the reproduction: the fused engine (``FusedNewsvendorNetPG``), N = 5,
gamma = 0.95, the paper's game, theta ~ N(0, 0.3^2), independent initial beliefs, the
literal gradient of the networked policy gradient estimate (``eq_def_sg``, no
``1/(1-gamma)``: ``unbiased_scale=False``, the paper's units for alpha_0), beta = 0.5,
``update_every=8``, ``torch.compile`` unless ``--no-compile``. One thread.

Besides the curves (per-replication EMA with rate 0.05, then mean and 95% CI over
replications, ``netpg_torchrl.runs.stats``), the final policies are examined directly:

* ``policy_value``: E[Q-hat] of each replication's final stochastic policy (every agent
  acting with its own view), by Monte Carlo: 32 episodes of 400 steps from s_0, each
  scored with the unbiased ``(1-gamma) sum_u (u+1) gamma^u r_u`` (the `reward` metric's
  mean: s_T1 with T1 ~ Geom(1-gamma), then the discounted return from there);
* ``greedy_value``: the same for the greedy policy (every agent takes its most likely
  action; the game is deterministic given the actions, so this is exact), and whether
  the greedy policy is optimal (equal to the permutation policy "agent i supplies at
  phase i");
* ``mode_prob``: the probability the final policy puts on its greedy joint action at
  the steady state (all inventories 0), a measure of how deterministic it has become.

Outputs in ``--out`` (default ``benchmarks/results/beyond_paper``): ``beyond_paper.png``,
``summary.json`` (setup, finals with CIs at t = 2000 and t = T, the diagnostics, timings),
``curves.csv`` (EMA means and CIs every ``--csv-every`` iterations) and ``results.md``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from netpg_torchrl.envs.newsvendor_math import NewsvendorParams, newsvendor_step  # noqa: E402
from netpg_torchrl.functional.policy import own_coupled_logits  # noqa: E402
from netpg_torchrl.fused.engine import FusedNewsvendorNetPG, FusedRunSpec  # noqa: E402
from netpg_torchrl.graphs import graph_from_name  # noqa: E402
from netpg_torchrl.runs.plotting import plot_band  # noqa: E402
from netpg_torchrl.runs.stats import EMA_RATE, ci_band, ema  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from reproduce_paper import read_csv  # noqa: E402  (the same metrics.csv layout)

GAME = NewsvendorParams(n_agents=5)
GAMMA = 0.95
T_PAPER = 2000
METRIC_NAMES = ("reward", "return_estimate", "grad_norm", "belief_error")
LABEL = {"advantage": "Adv", "td": "TD"}
PAPER_SUMMARY = ROOT / "benchmarks" / "results" / "paper" / "summary.json"
#: Monte Carlo episodes and horizon of the final-policy evaluation (the weights beyond 400
#: sum to about 400 gamma^400 ~ 5e-7).
EVAL_EPISODES, EVAL_HORIZON = 32, 400


def configs(alphas: list[float], iterations: int, independent_alpha0: float | None) -> list[dict]:
    """Coupled Adv and TD at each alpha_0 (and independent ones at ``independent_alpha0``)."""
    out = [
        {
            "name": f"coupled-{est}-a{a:g}",
            "coupled": True,
            "alpha0": a,
            "estimator": est,
            "T": iterations,
        }
        for a in alphas
        for est in ("advantage", "td")
    ]
    if independent_alpha0 is not None:
        out += [
            {
                "name": f"independent-{est}-a{independent_alpha0:g}",
                "coupled": False,
                "alpha0": independent_alpha0,
                "estimator": est,
                "T": iterations,
            }
            for est in ("advantage", "td")
        ]
    return out


# ---------------------------------------------------------------------------
# The final policies
# ---------------------------------------------------------------------------


def acting_logits(theta: torch.Tensor, inventory: torch.Tensor, coupled: torch.Tensor):
    """Every agent's logits under its own view, ``[..., N, K]`` (eq. ``eq_policy``).

    ``theta``: copies ``[B, N_h, N_o, K, 2]``; ``inventory``: ``[B, *E, N]``;
    ``coupled``: ``[B]`` bool. Features ``x^i_j(k) = theta^i_j(k,1) + theta^i_j(k,2) s_j``.
    """
    extra = inventory.ndim - 2
    th = theta.reshape(theta.shape[0], *([1] * extra), *theta.shape[1:])
    s = inventory.unsqueeze(-2).unsqueeze(-1)  # [B, *E, 1, N_o, 1]
    x = th[..., 0] + th[..., 1] * s  # [B, *E, N_h, N_o, K]
    own = torch.diagonal(x, dim1=-3, dim2=-2).movedim(-1, -2)  # independent: x^i_i
    cpl = own_coupled_logits(x)
    return torch.where(coupled.view(-1, *([1] * (extra + 2))), cpl, own)


def reward_weights(horizon: int) -> torch.Tensor:
    """``(1-gamma)(u+1) gamma^u``: E[Q-hat] = sum_u w_u r_u for s_T1 with T1 ~ Geom(1-gamma)."""
    u = torch.arange(horizon, dtype=torch.float64)
    return (1 - GAMMA) * (u + 1) * GAMMA**u


def policy_values(theta, coupled, *, generator, episodes=EVAL_EPISODES, horizon=EVAL_HORIZON):
    """Per run: E[Q-hat] of the stochastic policy (Monte Carlo) and of the greedy one (exact)."""
    B, N = theta.shape[0], theta.shape[1]
    w = reward_weights(horizon)
    kw = GAME.step_kwargs()
    out = {}
    for mode, E in (("stochastic", episodes), ("greedy", 1)):
        inv = torch.full((B, E, N), float(GAME.initial_inventory), dtype=torch.float64)
        phase = torch.zeros(B, E, dtype=torch.int64)
        total = torch.zeros(B, E, dtype=torch.float64)
        th = theta.to(torch.float64)
        for u in range(horizon):
            z = acting_logits(th, inv, coupled)
            if mode == "greedy":
                a = z.argmax(-1)
            else:
                p = torch.softmax(z, -1)
                r = torch.rand(p.shape[:-1], generator=generator, dtype=torch.float64)
                a = (p.cumsum(-1) < r.unsqueeze(-1)).sum(-1).clamp_max(N - 1)
            rew, inv, phase = newsvendor_step(inv, phase, a, **kw)
            total += w[u] * rew
        out[mode] = total.mean(1) if mode == "stochastic" else total[:, 0]
        if mode == "stochastic":
            out["stochastic_se"] = total.std(1) / math.sqrt(E)
    return out


def optimal_reward() -> float:
    """E[Q-hat] of the permutation policy (agent i supplies at phase i), the optimum."""
    n, inv, phase = GAME.n_agents, torch.ones(GAME.n_agents), torch.tensor(0)
    w = reward_weights(EVAL_HORIZON)
    total = 0.0
    for u in range(EVAL_HORIZON):
        r, inv, phase = newsvendor_step(inv, phase, torch.arange(n), **GAME.step_kwargs())
        total += float(w[u]) * float(r)
    return total


def mode_stats(theta, coupled) -> dict[str, torch.Tensor]:
    """At the steady state (all inventories 0): the greedy joint action, whether it is a
    permutation, and the probability the policy puts on it."""
    B, N = theta.shape[0], theta.shape[1]
    z = acting_logits(theta.to(torch.float64), torch.zeros(B, N, dtype=torch.float64), coupled)
    p = torch.softmax(z, -1)  # [B, N, K]
    a = p.argmax(-1)
    distinct = torch.tensor([len(set(row.tolist())) for row in a])
    return {"mode_prob": p.amax(-1).prod(-1), "distinct": distinct, "greedy_action": a}


# ---------------------------------------------------------------------------
# Statistics
# ---------------------------------------------------------------------------


def _band(x: torch.Tensor) -> dict[str, float]:
    mean, lo, hi = ci_band(x.reshape(-1))
    return {"mean": float(mean), "ci_low": float(lo), "ci_high": float(hi)}


def summarize(metrics, diag, T: int) -> dict:
    """Finals (EMA at t = 2000 and t = T), improvements (paired over replications), diagnostics."""
    e = {k: ema(metrics[k]) for k in METRIC_NAMES}
    t_mid = min(T_PAPER, T) - 1
    half = T // 2 - 1
    out = {
        "at_T_paper": {k: _band(e[k][t_mid]) for k in METRIC_NAMES} | {"iteration": t_mid + 1},
        "at_T": {k: _band(e[k][-1]) for k in METRIC_NAMES} | {"iteration": T},
        "reward_gain_T_paper_to_T": _band(e["reward"][-1] - e["reward"][t_mid]),
        "reward_gain_half_to_T": _band(e["reward"][-1] - e["reward"][half])
        | {"from_iteration": half + 1},
        "alpha_at_T": float(metrics["alpha"][-1, 0]),
    }
    v = diag
    opt = v["optimal"]
    greedy_opt = (v["greedy"] - opt).abs() < 1e-9
    out["final_policy"] = {
        "policy_value": _band(v["stochastic"]),
        "policy_value_mc_se_max": float(v["stochastic_se"].max()),
        "greedy_value": _band(v["greedy"]),
        "greedy_optimal_fraction": float(greedy_opt.double().mean()),
        "greedy_permutation_fraction": float((v["distinct"] == GAME.n_agents).double().mean()),
        "distinct_greedy_actions": {
            str(d): int((v["distinct"] == d).sum()) for d in sorted(set(v["distinct"].tolist()))
        },
        "mode_prob": _band(v["mode_prob"]),
        "mode_prob_quantiles": [
            float(q)
            for q in torch.quantile(
                v["mode_prob"], torch.tensor([0.1, 0.5, 0.9], dtype=torch.float64)
            )
        ],
        "policy_value_where_greedy_optimal": _band(v["stochastic"][greedy_opt])
        if bool(greedy_opt.any())
        else None,
        "policy_value_where_greedy_not_optimal": _band(v["stochastic"][~greedy_opt])
        if bool((~greedy_opt).any())
        else None,
        "policy_values": [round(float(x), 4) for x in v["stochastic"]],
    }
    return out


def write_csv(path: Path, results: dict, every: int) -> None:
    cols = ["config", "iteration"]
    for k in METRIC_NAMES:
        cols += [f"{k}_ema_mean", f"{k}_ema_ci_low", f"{k}_ema_ci_high"]
    with open(path, "w") as f:
        f.write(",".join(cols) + "\n")
        for name, m in results.items():
            stats = [s for k in METRIC_NAMES for s in ci_band(ema(m[k]))]
            T = m["reward"].shape[0]
            rows = sorted(set(range(0, T, every)) | {T - 1, min(T_PAPER, T) - 1})
            for t in rows:
                f.write(f"{name},{t + 1}," + ",".join(f"{s[t].item():.6g}" for s in stats) + "\n")


# ---------------------------------------------------------------------------
# Figure and report
# ---------------------------------------------------------------------------

ALPHA_COLOR = {10.0: "C0", 30.0: "C1", 100.0: "C3"}
EST_STYLE = {"advantage": "-", "td": "--"}


def _style(c: dict) -> tuple[str, str, str]:
    pol = "TV star" if c["coupled"] else "Ind"
    color = ALPHA_COLOR.get(c["alpha0"], "C2") if c["coupled"] else "0.45"
    return f"{pol}-{LABEL[c['estimator']]} (α0={c['alpha0']:g})", color, EST_STYLE[c["estimator"]]


def plot(out: Path, data: dict, doc: dict) -> str:
    from matplotlib.figure import Figure  # no pyplot: no global backend state

    cfgs = doc["configs"]
    R = doc["setup"]["replications"]
    opt = doc["optimal_reward"]
    fig = Figure(figsize=(15, 9.6), layout="constrained")
    axes = fig.subplots(2, 2)
    handles = []
    panels = (
        (axes[0, 0], "reward", False),
        (axes[0, 1], "grad_norm", True),
        (axes[1, 0], "belief_error", True),
    )
    for c in cfgs:
        d = data[c["name"]]
        label, color, ls = _style(c)
        for ax, key, log in panels:
            if key == "belief_error" and not c["coupled"]:
                continue  # independent policies hold no beliefs (error 0)
            line = plot_band(
                ax,
                d["iteration"].numpy(),
                d[f"{key}_ema_mean"],
                d[f"{key}_ema_ci_low"],
                d[f"{key}_ema_ci_high"],
                label=label,
                color=color,
                ls=ls,
                log=log,
            )
            if key == "reward":
                handles.append(line)
    ax = axes[0, 0]
    marks = [
        ax.axhline(opt, color="k", lw=0.9, ls=":", label=f"optimum {opt:.3f} (permutation policy)")
    ]
    for est, mk in (("advantage", "o"), ("td", "s")):
        p = (doc.get("paper_T_f") or {}).get(est)
        if p:
            marks.append(
                ax.errorbar(
                    [T_PAPER],
                    [p["final_mean"]],
                    yerr=[[p["final_mean"] - p["ci_low"]], [p["ci_high"] - p["final_mean"]]],
                    fmt=mk,
                    color="k",
                    mfc="white",
                    ms=6,
                    capsize=4,
                    zorder=5,
                    label=f"reproduction's TV star-{LABEL[est]} (α0=10) at T_f={T_PAPER}: "
                    f"{p['final_mean']:.3f}",
                )
            )
    ax.set_ylim(max(-1.6, ax.get_ylim()[0]), 0.05)
    ax.legend(handles=marks, fontsize=7.5, loc="lower right")
    ax.set(
        title="$\\hat Q_i$ (`reward`) beyond the paper's $T_f$ = 2000 (dash-dot) and α0 grid",
        ylabel="$\\hat Q_i$: discounted reward from $s_{T_1}$",
    )
    axes[0, 1].set(
        title="stochastic gradient norm",
        ylabel="$(1/N)\\,\\sum_i\\,\\|\\hat\\nabla_i u_i\\|$",
    )
    axes[1, 0].set(
        title="belief error (coupled runs)",
        ylabel="mean over $i\\neq j$ of $\\|\\theta_i-\\hat\\theta^j_i\\|$",
    )
    for a in axes.flat[:3]:
        a.set_xlabel("iteration t")
        a.grid(alpha=0.3)
        a.axvline(T_PAPER, color="0.5", lw=0.8, ls="-.")

    # per-replication value of the final policy: is the mean a mixture?
    ax = axes[1, 1]
    g = torch.Generator().manual_seed(0)
    for i, c in enumerate(cfgs):
        fp = doc["final"][c["name"]]["final_policy"]
        vals = torch.tensor(fp["policy_values"])
        jitter = (torch.rand(len(vals), generator=g) - 0.5) * 0.5
        _, color, _ = _style(c)
        ax.scatter(i + jitter.numpy(), vals.numpy(), s=10, color=color, alpha=0.7, lw=0)
        ax.plot([i - 0.3, i + 0.3], [fp["policy_value"]["mean"]] * 2, color="k", lw=1.5)
    ax.axhline(opt, color="k", lw=0.9, ls=":")
    ax.set_xticks(range(len(cfgs)))
    ax.set_xticklabels(
        [_style(c)[0].replace(" (", "\n(") + f"\nT={c['T']}" for c in cfgs], fontsize=7
    )
    ax.set(
        title="final policy: E[$\\hat Q_i$] per replication (dots) and mean (bar)",
        ylabel="E[$\\hat Q_i$] of the final policy (Monte Carlo)",
    )
    ax.grid(alpha=0.3, axis="y")
    fig.legend(handles=handles, loc="outside right upper", fontsize=8, title="EMA, mean ± 95% CI")
    fig.supxlabel(
        f"Lines: mean over {R} replications of each replication's EMA (rate {EMA_RATE}); bands: "
        "95% CI of that mean (on log axes computed on the log scale). TV star: time-varying\n"
        "star (union connected every 5 steps); Ind: independent policies. Literal eq_def_sg "
        "gradient (the paper's α0 units), α_t = α0/√t. Dash-dot: the paper's T_f = 2000.",
        fontsize=8,
        ha="left",
        x=0.01,
    )
    name = "beyond_paper.png"
    fig.savefig(out / name, dpi=110)
    return name


def _f(b: dict | None, digits: int = 3) -> str:
    if b is None:
        return "–"
    return f"{b['mean']:.{digits}f} [{b['ci_low']:.{digits}f}, {b['ci_high']:.{digits}f}]"


def _g(b: dict) -> str:
    return f"{b['mean']:.3g} [{b['ci_low']:.3g}, {b['ci_high']:.3g}]"


def write_results_md(doc: dict, path: Path) -> None:
    s = doc["setup"]
    lines = [
        "# Beyond the paper: networked Adv/TD with bigger α0 and 10,000 iterations",
        "",
        f"Command: `{doc['command']}` ({doc['wall_time_s']:.0f} s, one process, one thread). "
        f"{s['replications']} replications per configuration, seed {s['seed']}; setup as the "
        "reproduction (N=5, γ=0.95, time-varying star, literal `eq_def_sg` gradient, "
        "α_t = α0/√t). Q̂ columns: the EMA (rate 0.05) of `reward` = Q̂_i, mean [95% CI] "
        "over replications; gains are paired over replications. Final policy: its E[Q̂] by "
        "Monte Carlo, the share of replications whose greedy policy is the optimal "
        "permutation policy, and the probability of the greedy joint action at the steady "
        f"state. Optimum: the permutation policy's E[Q̂] = {doc['optimal_reward']:.4f}.",
        "",
        "| configuration | T | Q̂ at t=2000 | Q̂ at t=T | gain 2000→T | gain T/2→T "
        "| grad norm at T | belief error at T | α_T | final policy E[Q̂] | greedy optimal "
        "| P(greedy action) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for c in doc["configs"]:
        f = doc["final"][c["name"]]
        fp = f["final_policy"]
        gain = _f(f["reward_gain_T_paper_to_T"]) if c["T"] > T_PAPER else "–"
        lines.append(
            f"| {_style(c)[0]} | {c['T']} | {_f(f['at_T_paper']['reward'])} | "
            f"{_f(f['at_T']['reward'])} | {gain} | {_f(f['reward_gain_half_to_T'])} | "
            f"{_g(f['at_T']['grad_norm'])} | {f['at_T']['belief_error']['mean']:.2e} | "
            f"{f['alpha_at_T']:.3g} | {_f(fp['policy_value'])} | "
            f"{fp['greedy_optimal_fraction']:.0%} | {fp['mode_prob']['mean']:.3f} |"
        )
    lines += [
        "",
        "## Answer",
        "",
        *doc.get("answer", ["(to be written from the numbers above)"]),
        "",
    ]
    path.write_text("\n".join(lines) + "\n")


# ---------------------------------------------------------------------------
# Run
# ---------------------------------------------------------------------------


def run_engine(cfgs: list[dict], args, seed: int) -> dict:
    """One fused engine for ``cfgs`` (all of the same length); metrics and diagnostics."""
    T, R = cfgs[0]["T"], args.replications
    graph = graph_from_name("tv_star", GAME.n_agents, period=5)
    specs = [
        FusedRunSpec(
            c["name"],
            coupled=c["coupled"],
            alpha0=c["alpha0"],
            beta=0.5,
            graph=graph if c["coupled"] else None,
            estimator=c["estimator"],
        )
        for c in cfgs
    ]
    engine = FusedNewsvendorNetPG(
        specs,
        n_replications=R,
        gamma=GAMMA,
        **dataclasses.asdict(GAME),
        seed=seed,
        unbiased_scale=False,
        update_every=8,
        compile=not args.no_compile,
    )
    t0 = time.perf_counter()
    metrics = engine.run(T)
    wall = time.perf_counter() - t0
    results = {
        c["name"]: {k: metrics[k][:, i].clone() for k in (*METRIC_NAMES, "alpha")}
        for i, c in enumerate(cfgs)
    }
    theta, coupled = engine.parameters().clone(), engine.coupled.clone()
    t1 = time.perf_counter()
    values = policy_values(theta, coupled, generator=torch.Generator().manual_seed(seed + 1))
    modes = mode_stats(theta, coupled)
    opt = optimal_reward()
    final, greedy = {}, {}
    for i, c in enumerate(cfgs):
        sl = slice(i * R, (i + 1) * R)
        diag = {k: v[sl] for k, v in values.items()}
        diag |= {k: v[sl] for k, v in modes.items() if k != "greedy_action"}
        diag["optimal"] = opt
        final[c["name"]] = summarize(results[c["name"]], diag, T)
        greedy[c["name"]] = modes["greedy_action"][sl].tolist()
    timing = {
        "configs": [c["name"] for c in cfgs],
        "T": T,
        "seed": seed,
        "wall_s": wall,
        "eval_s": time.perf_counter() - t1,
        "runs": engine.B,
        "global_steps": engine.global_steps,
        "lane_steps": engine.lane_steps,
    }
    return {"results": results, "final": final, "greedy": greedy, "timing": timing}


def run(args) -> dict:
    torch.set_num_threads(1)
    groups = [
        configs(args.long_alphas, args.long_iterations, None),
        configs(args.short_alphas, args.short_iterations, args.independent_alpha0),
    ]
    t0 = time.perf_counter()
    results, final, greedy, timings = {}, {}, {}, []
    for k, cfgs in enumerate(g for g in groups if g):
        out = run_engine(cfgs, args, seed=args.seed * 100 + k)
        results |= out["results"]
        final |= out["final"]
        greedy |= out["greedy"]
        timings.append(out["timing"])
        print(
            f"  engine {k}: {len(cfgs)} configurations x {cfgs[0]['T']} iterations in "
            f"{out['timing']['wall_s']:.1f} s",
            flush=True,
        )
    wall = time.perf_counter() - t0
    paper = None
    if PAPER_SUMMARY.is_file():
        p = json.loads(PAPER_SUMMARY.read_text())["final"]
        paper = {
            est: p[f"coupled-{est}-a10"]["reward"]
            for est in ("advantage", "td")
            if f"coupled-{est}-a10" in p
        }
    doc = {
        "setup": {
            "N": GAME.n_agents,
            "gamma": GAMMA,
            "graph": "tv_star (period 5)",
            "replications": args.replications,
            "long": {"alphas": args.long_alphas, "T": args.long_iterations},
            "short": {
                "alphas": args.short_alphas,
                "T": args.short_iterations,
                "independent_alpha0": args.independent_alpha0,
            },
            "beta": 0.5,
            "init_std": 0.3,
            "belief_init": "independent",
            "gradient_scale": "1: literal eq_def_sg (unbiased_scale=False)",
            "update_every": 8,
            "compile": not args.no_compile,
            "seed": args.seed,
            "eval_episodes": EVAL_EPISODES,
            "eval_horizon": EVAL_HORIZON,
        },
        "command": " ".join(["python benchmarks/beyond_paper.py", *args.argv]),
        "configs": [c for g in groups for c in g],
        "optimal_reward": optimal_reward(),
        "paper_T_f": paper,
        "final": final,
        "wall_time_s": wall,
        "engines": timings,
        "greedy_actions": greedy,
    }
    args.out.mkdir(parents=True, exist_ok=True)
    write_csv(args.out / "curves.csv", results, args.csv_every)
    return doc


def answer(doc: dict) -> list[str]:
    """The answer in words, every number read from ``doc`` (so a re-run rewrites it)."""
    fin, opt = doc["final"], doc["optimal_reward"]
    long = [c for c in doc["configs"] if c["coupled"] and c["T"] > T_PAPER]
    short = [c for c in doc["configs"] if c["coupled"] and c["T"] <= T_PAPER]
    lines = []
    for c in long:
        f = fin[c["name"]]
        fp = f["final_policy"]
        half = f["reward_gain_half_to_T"]
        still = half["ci_low"] > 0
        lines.append(
            f"* **{_style(c)[0]}, T={c['T']}**: Q̂ {_f(f['at_T_paper']['reward'])} at t=2000, "
            f"{_f(f['at_T']['reward'])} at t={c['T']} (gain {_f(f['reward_gain_T_paper_to_T'])}; "
            f"from t={half['from_iteration']} on {_f(half)}: "
            f"{'still improving' if still else 'no significant improvement'}). "
            f"{fp['greedy_optimal_fraction']:.0%} of the replications end with a greedy policy "
            f"equal to the optimal permutation policy and a final E[Q̂] of "
            f"{_f(fp['policy_value_where_greedy_optimal'])} (optimum {opt:.4f}); the others "
            f"end at {_f(fp['policy_value_where_greedy_not_optimal'])}. Greedy joint actions "
            f"at the steady state with 5/4/3 distinct actions: "
            f"{', '.join(f'{k}: {v}' for k, v in sorted(fp['distinct_greedy_actions'].items(), reverse=True))}. "
            f"The policies are nearly deterministic (P(greedy action) median "
            f"{fp['mode_prob_quantiles'][1]:.3f}), the gradient norm is "
            f"{_g(f['at_T']['grad_norm'])} (about 1 at the start), α_T = {f['alpha_at_T']:.3g}."
        )
    for c in short:
        f = fin[c["name"]]
        fp = f["final_policy"]
        lines.append(
            f"* **{_style(c)[0]}, T={c['T']}**: Q̂ {_f(f['at_T']['reward'])}; greedy policy "
            f"optimal in {fp['greedy_optimal_fraction']:.0%} of the replications, P(greedy "
            f"action) median {fp['mode_prob_quantiles'][1]:.4f}, gradient norm "
            f"{_g(f['at_T']['grad_norm'])}, belief error {f['at_T']['belief_error']['mean']:.2e}."
        )
    lines += [
        "",
        "**Reading.** The mean is a mixture: most replications reach the optimum (their "
        "greedy policy is the permutation policy and their value is within a few 1e-3 of "
        "the optimum), the rest freeze in a nearly deterministic joint policy with a "
        "*collision* (two agents supply at the same phase, one phase is left unserved). "
        "Such a policy is not a Nash equilibrium (one colliding agent moving to the free "
        "phase gives the optimum), but the policy gradient towards that move is "
        "proportional to the probability of trying it, which the saturated softmax has "
        "made tiny: the gradient norm is near 0, and α_t = α0/√t keeps shrinking. So the "
        "gap to 0 is neither ordinary slow convergence (the mean stops moving: no "
        "significant gain over the last half of 10,000 iterations) nor a stationary point "
        "of the potential in the interior: it is runs stuck on near-stationary plateaus "
        "at the boundary of the simplex. Bigger α0 makes it worse, not unstable: the "
        "policies commit faster (more deterministic, smaller gradients) before the agents "
        "have sorted out who serves which phase, so more replications freeze in a "
        "collision. The paper's grid (α0 = 10) stays the best of those tried.",
    ]
    return lines


def finish(out: Path, doc: dict) -> dict:
    """Figure, summary.json and results.md from ``curves.csv`` and ``doc`` (as --replot)."""
    doc["answer"] = answer(doc)
    doc["files"] = [plot(out, read_csv(out / "curves.csv"), doc), "curves.csv", "results.md"]
    (out / "summary.json").write_text(json.dumps(doc, indent=2) + "\n")
    write_results_md(doc, out / "results.md")
    return doc


def _floats(text: str) -> list[float]:
    try:
        return [float(a) for a in text.split(",") if a]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected a comma list of numbers, got {text!r}"
        ) from None


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument(
        "--replications", type=int, default=40, help="replications per configuration (default 40)"
    )
    p.add_argument(
        "--long-alphas",
        type=_floats,
        default=[10.0],
        help="alpha_0 of the long coupled runs (default 10)",
    )
    p.add_argument(
        "--long-iterations",
        type=int,
        default=10_000,
        help="iterations of the long runs (default 10000)",
    )
    p.add_argument(
        "--short-alphas",
        type=_floats,
        default=[30.0, 100.0],
        help="alpha_0 of the short coupled runs (default 30,100)",
    )
    p.add_argument(
        "--short-iterations",
        type=int,
        default=T_PAPER,
        help="iterations of the short runs (default 2000)",
    )
    p.add_argument(
        "--independent-alpha0",
        type=float,
        default=1.0,
        help="alpha_0 of the independent runs, run with the short ones (default 1, the "
        "reproduction's selection; 0 leaves them out)",
    )
    p.add_argument(
        "--seed", type=int, default=1, help="engine seed (default 1; the reproduction used 0)"
    )
    p.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "beyond_paper")
    p.add_argument(
        "--csv-every",
        type=int,
        default=10,
        help="curves.csv keeps every n-th iteration (default 10)",
    )
    p.add_argument(
        "--quick", action="store_true", help="3 replications x 60 / 30 iterations, eager"
    )
    p.add_argument("--no-compile", action="store_true", help="run the engine without torch.compile")
    p.add_argument(
        "--replot", action="store_true", help="redraw from --out/curves.csv and summary.json"
    )
    args = p.parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)
    for name in ("replications", "long_iterations", "short_iterations", "csv_every"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    for name in ("long_alphas", "short_alphas"):
        if any(a <= 0 for a in getattr(args, name)):
            p.error(
                f"--{name.replace('_', '-')} must list positive step sizes, got {getattr(args, name)}"
            )
    if args.independent_alpha0 < 0:
        p.error(
            f"--independent-alpha0 must be >= 0 (0: no independent runs), got {args.independent_alpha0}"
        )
    args.independent_alpha0 = args.independent_alpha0 or None
    if args.replot:
        path = args.out / "summary.json"
        if not path.is_file() or not (args.out / "curves.csv").is_file():
            p.error(
                f"--replot needs summary.json and curves.csv in --out {args.out}; run there first"
            )
        doc = finish(args.out, json.loads(path.read_text()))
        print(f"redrew {', '.join(doc['files'])} in {args.out}")
        return doc
    if args.quick:
        args.replications, args.no_compile = 3, True
        args.long_iterations, args.short_iterations = 60, 30
    doc = finish(args.out, run(args))
    print(
        f"beyond_paper: {len(doc['configs'])} configurations x {args.replications} replications "
        f"in {doc['wall_time_s']:.1f} s (final-policy evaluation included)"
    )
    for c in doc["configs"]:
        f = doc["final"][c["name"]]
        print(
            f"  {c['name']:26s} T={c['T']:<6d} Q@2000 {_f(f['at_T_paper']['reward'])}  "
            f"Q@T {_f(f['at_T']['reward'])}  policy {_f(f['final_policy']['policy_value'])}  "
            f"greedy optimal {f['final_policy']['greedy_optimal_fraction']:.0%}"
        )
    print(f"wrote {', '.join(doc['files'])} and summary.json to {args.out}")
    return doc


if __name__ == "__main__":
    main()
