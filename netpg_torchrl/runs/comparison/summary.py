"""Aggregation of trial records across seeds (``runs.stats.seed_ci``) and the Markdown report."""

from __future__ import annotations

import math

from netpg_torchrl.runs.comparison.settings import ComparisonSettings
from netpg_torchrl.runs.stats import seed_ci

__all__ = [
    "ALGO_LABEL",
    "ALGO_ORDER",
    "REACH_FRACTION",
    "aggregate",
    "algo_rank",
    "env_settings",
    "markdown",
    "summarize_algo",
    "targets",
]

ALGO_LABEL = {
    "netpg": "NetPG (coupled, tv-star)",
    "ind": "Ind (independent PG)",
    "ippo": "IPPO",
    "mappo": "MAPPO",
}
#: Row order of the tables (drop-in variants ``netpg_<name>`` right after ``netpg``).
ALGO_ORDER = ["netpg", "ind", "ippo", "mappo"]
#: Newsvendor target: "reaches the optimum" = a mean team value within this fraction of the
#: random-to-optimum gap of the optimum (``optimum - 0.01 (optimum - random)``; the
#: stochastic policies' values approach the deterministic optimum only in the limit).
REACH_FRACTION = 0.01


def algo_rank(algo: str) -> tuple[int, str]:
    """Sort key of the rows: ``netpg``, its drop-in variants, ``ind``, ``ippo``, ``mappo``."""
    if algo.startswith("netpg_"):
        return (0, algo)
    return (ALGO_ORDER.index(algo) if algo in ALGO_ORDER else 9, "" if algo == "netpg" else algo)


def _mean(points: list[dict], key: str) -> float:
    return sum(p[key] for p in points) / len(points)


def _curve_point(points: list[dict], **extra) -> dict:
    c = seed_ci([p["value"] for p in points])
    c.update(env_steps=_mean(points, "env_steps"), wall_s=_mean(points, "wall_s"),
             cpu_s=_mean(points, "cpu_s"), **extra)  # fmt: skip
    return c


def summarize_algo(runs: list[dict], parts: list[dict], algo: str) -> dict:
    """One algorithm of one env: the CI curve over its seeds' evaluation points, the finals.

    ``runs`` are all its runs (``{"seed", "points", "stopped_by"}``), ``parts`` the trial
    records they came from. Curve point ``k`` is the ``k``-th evaluation of every run;
    if some runs were evaluated more often, a last ``final_only`` point pools the finals.
    """
    finals = [run["points"][-1] for run in runs]
    n_common = min(len(run["points"]) for run in runs)
    curve = [_curve_point([run["points"][k] for run in runs]) for k in range(n_common)]
    if any(len(run["points"]) > n_common for run in runs):
        curve.append(_curve_point(finals, final_only=True))
    return {
        "label": parts[0].get("settings", {}).get("label") or ALGO_LABEL.get(algo, algo),
        "final": seed_ci([p["value"] for p in finals]),
        "final_per_seed": [p["value"] for p in finals],
        "env_steps": seed_ci([p["env_steps"] for p in finals]),
        "wall_s": seed_ci([p["wall_s"] for p in finals]),
        "cpu_s": seed_ci([p["cpu_s"] for p in finals]),
        "stopped_by": sorted({str(run["stopped_by"]) for run in runs}),
        "n_seeds": len(runs),
        "job_s": sum(p["job_s"] for p in parts),
        "settings": parts[0]["settings"],
        "curve": curve,
        "runs": runs,
    }


def env_settings(name: str, s: ComparisonSettings) -> dict:
    """The yardstick and budget of env ``name``, as the report states them."""
    b = s.budget(name)
    out = {
        "eval": f"evaluate_team_value: {b.eval_episodes} episodes, horizon {b.horizon}, "
        f"gamma {b.gamma}, seed {b.eval_seed}, stochastic policy, from the reset state",
        "env_step_budget_per_run": b.env_steps,
        "training_cpu_cap_per_run_s": b.cpu_cap_s,
        "eval_points": b.eval_points,
        "seeds": s.seeds,
        "ci": "95% Student-t interval across seeds",
    }
    if name == "newsvendor":
        out["env"] = "NewsvendorEnv(n_agents=5, D=1, c_o=0.3, c_s=0.1, s0=1)"
        out["ppo_train_env"] = "same, max_steps=100 (truncation)"
    else:
        out["env"] = (f"VmasEnv('balance', n_agents={s.balance_agents}, "
                      f"max_steps={s.balance_max_steps}, continuous_actions=True)")  # fmt: skip
    return out


def aggregate(results: list[dict], s: ComparisonSettings) -> dict:
    """Trial records -> per env ``{"settings", "algorithms", "references", "errors", "todo"}``."""
    envs: dict[str, dict] = {}
    for name in s.envs:
        envs[name] = {"settings": env_settings(name, s), "algorithms": {}, "references": {},
                      "errors": [], "todo": []}  # fmt: skip
    grouped: dict[tuple[str, str], list[dict]] = {}
    for res in results:
        env = envs[res["env"]]
        if "error" in res:
            env["errors"].append({k: res[k] for k in ("job", "error", "traceback")})
            continue
        if "refs" in res:
            env["references"] = res["refs"]
            continue
        grouped.setdefault((res["env"], res["algo"]), []).append(res)
    for (env_name, algo), parts in grouped.items():
        runs = [run for p in parts for run in p["runs"]]
        envs[env_name]["algorithms"][algo] = summarize_algo(runs, parts, algo)
    for env_name, env in envs.items():
        for algo in ("netpg", "ippo", "mappo") + (("ind",) if env_name == "newsvendor" else ()):
            if algo not in env["algorithms"]:
                msg = f"{algo} missing on {env_name}"
                errs = [
                    e["error"] for e in env["errors"] if e["job"].startswith(f"{env_name}/{algo}")
                ]
                env["todo"].append(msg + (f": {errs[0]}" if errs else ""))
        if env_name == "balance":
            env["todo"].append(
                "Ind (independent PG) on balance not run: the brief asks for baselines plus "
                "NetPG there; make_dropin_netpg(coupled=False) would give it."
            )
        env["targets"] = targets(env_name, env)
    return envs


def _first_reach(points: list[dict], threshold: float, key: str = "value") -> dict | None:
    for p in points:
        if p[key] >= threshold:
            return p
    return None


def _newsvendor_target(env: dict) -> dict:
    """Env steps to the optimum (``REACH_FRACTION`` of the gap) per algorithm, vs 2x IPPO's."""
    refs = env["references"]
    if "optimal" not in refs or "random" not in refs:
        return {"error": "references missing"}
    opt, rnd = refs["optimal"]["mean"], refs["random"]["mean"]
    thr = opt - REACH_FRACTION * (opt - rnd)
    rows = {}
    for algo, res in env["algorithms"].items():
        reach = _first_reach(res["curve"], thr, "mean")
        per_seed = [_first_reach(run["points"], thr) for run in res["runs"]]
        best = max(res["curve"], key=lambda c: c["mean"])
        rows[algo] = {
            "label": res["label"],
            "mean_curve_reaches_at_env_steps": None if reach is None else reach["env_steps"],
            "mean_curve_reaches_at_cpu_s": None if reach is None else reach["cpu_s"],
            "seeds_reaching": sum(p is not None for p in per_seed),
            "seeds_reach_env_steps": [None if p is None else p["env_steps"] for p in per_seed],
            "best": {k: best[k] for k in ("mean", "ci_low", "ci_high", "env_steps", "cpu_s")},
            "final": res["final"],
            "env_steps_at_end": res["env_steps"]["mean"],
        }
    ippo = rows.get("ippo", {}).get("mean_curve_reaches_at_env_steps")
    # the target is the drop-in path's: the fused engine's ``netpg`` is the reference row
    netpg = {a: r for a, r in rows.items() if a.startswith("netpg_")}
    reached = {a: r["mean_curve_reaches_at_env_steps"] for a, r in netpg.items()
               if r["mean_curve_reaches_at_env_steps"] is not None}  # fmt: skip
    best = min(reached, key=reached.get) if reached else (
        max(netpg, key=lambda a: netpg[a]["best"]["mean"]) if netpg else None
    )  # fmt: skip
    met = None
    if ippo is not None and best is not None:
        met = best in reached and reached[best] <= 2 * ippo
    return {
        "threshold": thr,
        "optimum": opt,
        "random": rnd,
        "rule": f"mean over seeds >= optimum - {REACH_FRACTION} (optimum - random)",
        "ippo_env_steps": ippo,
        "limit_env_steps": None if ippo is None else 2 * ippo,
        "best_netpg": best,
        "met": met,
        "algorithms": rows,
    }


def _value_at_cpu(run_points: list[dict], cpu: float) -> dict:
    """The first point at or past ``cpu`` (the run's last one if it never got there)."""
    for p in run_points:
        if p["cpu_s"] >= cpu:
            return p
    return run_points[-1]


def _balance_target(env: dict) -> dict:
    """Improvement over random at IPPO's CPU budget (and at equal total CPU) vs half of IPPO's."""
    refs = env["references"]
    if "random" not in refs or "ippo" not in env["algorithms"]:
        return {"error": "random reference or IPPO missing"}
    rnd = refs["random"]["mean"]
    ippo = env["algorithms"]["ippo"]
    cap = env["settings"]["training_cpu_cap_per_run_s"]
    gain_ippo = seed_ci([v - rnd for v in ippo["final_per_seed"]])
    half = 0.5 * gain_ippo["mean"]
    rows = {}
    for algo, res in env["algorithms"].items():
        if not algo.startswith("netpg"):
            continue
        at_cap = [_value_at_cpu(run["points"], cap) for run in res["runs"]]
        final = [run["points"][-1] for run in res["runs"]]
        row = {
            "label": res["label"],
            "gain_at_ippo_cpu": seed_ci([p["value"] - rnd for p in at_cap]),
            "cpu_s_at_reading": at_cap[0]["cpu_s"],
            "env_steps_at_reading": sum(p["env_steps"] for p in at_cap) / len(at_cap),
            "met_at_ippo_cpu": None,
        }
        row["met_at_ippo_cpu"] = row["gain_at_ippo_cpu"]["mean"] >= half
        if final[0]["cpu_s"] > 1.5 * cap:  # a cpu_cap_per_run variant: its own, longer end
            row["gain_at_end"] = seed_ci([p["value"] - rnd for p in final])
            row["cpu_s_at_end"] = final[0]["cpu_s"]
            row["env_steps_at_end"] = sum(p["env_steps"] for p in final) / len(final)
            row["stopped_by"] = res["stopped_by"]
            row["met_at_end"] = row["gain_at_end"]["mean"] >= half
        rows[algo] = row
    return {
        "random": rnd,
        "ippo_gain": gain_ippo,
        "half_ippo_gain": half,
        "ippo_cpu_s": ippo["cpu_s"]["mean"],
        "rule": "NetPG's team value minus random, at the first evaluation with CPU >= the cap "
        "(whole trainer, R runs at once), vs half of IPPO's final gain over random",
        "met": any(r["met_at_ippo_cpu"] for r in rows.values()) if rows else None,
        "met_at_end": any(r.get("met_at_end", False) for r in rows.values()) if rows else None,
        "algorithms": rows,
    }  # fmt: skip


def targets(name: str, env: dict) -> dict:
    """Issue 12's target on ``env`` (see :func:`_newsvendor_target`, :func:`_balance_target`)."""
    try:
        return _newsvendor_target(env) if name == "newsvendor" else _balance_target(env)
    except (KeyError, ValueError, ZeroDivisionError) as exc:  # reported, never fatal
        return {"error": repr(exc)}


def fmt_ci(c: dict, digits: int = 3) -> str:
    """``mean [low, high]`` (just the mean where the interval is undefined)."""
    if not math.isfinite(c.get("ci_low", float("nan"))):
        return f"{c['mean']:.{digits}f}"
    return f"{c['mean']:.{digits}f} [{c['ci_low']:.{digits}f}, {c['ci_high']:.{digits}f}]"


def markdown(envs: dict, meta: dict) -> str:
    """``results.md``: the command and machine, the yardstick, one table per env."""
    lines = [
        "# NetPG vs baselines",
        "",
        f"Command: `{meta['command']}` — total wall time {meta['total_wall_s']:.0f} s on "
        f"{meta['machine']} (load average at start {meta['loadavg_start']}, "
        f"end {meta['loadavg_end']}).",
        "",
        "Team value = discounted common reward of the current stochastic joint policy from the "
        "reset state (Monte Carlo, same episodes/horizon/seed for every algorithm); final value "
        "= last evaluation of each run; mean and 95% Student-t CI across seeds. Wall/CPU = "
        "training time per run, evaluations excluded (NetPG/Ind: the whole batched engine, "
        "which runs all seeds at once). Each run stops at its env-step budget or its training "
        "CPU-time cap, whichever comes first (`stopped by`).",
        "",
        f"NetPG/Ind alpha0: {meta['alpha0_choice']}. PPO: `PPOConfig` defaults except "
        f"gamma=0.95 and {meta['ppo_overrides']} (pilot, see results.json `meta.pilot`).",
        "",
    ]
    for name, env in envs.items():
        st = env["settings"]
        lines += [f"## {name}", "", f"{st['env']}; {st['eval']}. Budget per run: "
                  f"{st['env_step_budget_per_run']:,} env steps or {st['training_cpu_cap_per_run_s']:.0f} CPU s "
                  f"of training, whichever first; {st['seeds']} seeds.", ""]  # fmt: skip
        lines += ["| algorithm | final team value [95% CI] | env steps / run | wall s / run | "
                  "CPU s / run | stopped by |",
                  "|---|---|---|---|---|---|"]  # fmt: skip
        for algo in sorted(env["algorithms"], key=algo_rank):
            r = env["algorithms"][algo]
            lines.append(
                f"| {r['label']} | {fmt_ci(r['final'])} | {r['env_steps']['mean']:,.0f} | "
                f"{r['wall_s']['mean']:.0f} | {r['cpu_s']['mean']:.0f} | {', '.join(r['stopped_by'])} |"
            )
        for ref in env["references"].values():
            if "mean" in ref:
                val = fmt_ci(ref) if "ci_low" in ref else f"{ref['mean']:.3f}"
                lines.append(f"| *{ref['label']}* | {val} | – | – | – | – |")
        for todo in env["todo"]:
            lines.append(f"| TODO | {todo} | | | | |")
        for err in env["errors"]:
            lines.append(f"| ERROR | `{err['job']}`: {err['error'][:120]} | | | | |")
        lines.append("")
        lines += _target_lines(name, env.get("targets") or targets(name, env))
    if meta.get("reading"):  # the run's written reading, added to results.json afterwards
        lines += ["## Reading", "", *[f"{para}\n" for para in meta["reading"]]]
    return "\n".join(lines) + "\n"


def _steps(x) -> str:
    return "not reached" if x is None else f"{x:,.0f}"


def _target_lines(name: str, t: dict) -> list[str]:
    """The target's paragraph and table of ``results.md``."""
    if "error" in t:
        return [f"Target: not evaluated ({t['error']}).", ""]
    if name == "newsvendor":
        verdict = {True: "**met**", False: "**missed**", None: "undecided"}[t["met"]]
        lines = [
            f"Target (issue 12): NetPG's best option reaches IPPO's final value (the optimum "
            f"{t['optimum']:.3f}) within 2x IPPO's env steps. Reached = {t['rule']} = "
            f"{t['threshold']:.3f}. IPPO's mean curve reaches it at {_steps(t['ippo_env_steps'])} "
            f"env steps, so the limit is {_steps(t['limit_env_steps'])}; best drop-in NetPG "
            "option: "
            f"`{t['best_netpg']}`: {verdict}. Steps are those of the evaluation points.",
            "",
            "| algorithm | mean curve reaches at env steps | seeds reaching | best mean "
            "[95% CI] | at env steps | final [95% CI] |",
            "|---|---|---|---|---|---|",
        ]
        for algo in sorted(t["algorithms"], key=algo_rank):
            r = t["algorithms"][algo]
            n = len(r["seeds_reach_env_steps"])
            lines.append(
                f"| {r['label']} | {_steps(r['mean_curve_reaches_at_env_steps'])} | "
                f"{r['seeds_reaching']}/{n} | {fmt_ci(r['best'])} | {r['best']['env_steps']:,.0f} "
                f"| {fmt_ci(r['final'])} |"
            )
        return [*lines, ""]
    verdict = {True: "**met**", False: "**missed**", None: "undecided"}
    lines = [
        f"Target (issue 12): NetPG's best option improves on random ({t['random']:.3f}) by at "
        f"least half of IPPO's improvement at the same CPU budget. IPPO's gain over random: "
        f"{fmt_ci(t['ippo_gain'])} at {t['ippo_cpu_s']:.0f} CPU s per run; half of it: "
        f"{t['half_ippo_gain']:.3f}. At IPPO's CPU per run for the whole NetPG trainer (its R "
        f"runs share it, the table's convention): {verdict[t['met']]}. At the end of the "
        f"longer budget of the variants with `CPU cap xR` (R x the cap, the total CPU of R "
        f"PPO runs, or the env-step budget if that comes first): {verdict[t['met_at_end']]}.",
        "",
        "| algorithm | gain over random at the cap [95% CI] | CPU s (trainer) | env steps / run "
        "| gain at its end [95% CI] | CPU s (trainer) | env steps / run | stopped by |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for algo in sorted(t["algorithms"], key=algo_rank):
        r = t["algorithms"][algo]
        end = r.get("gain_at_end")
        tail = "– | – | – | –" if end is None else (
            f"{fmt_ci(end)} | {r['cpu_s_at_end']:.0f} | {r['env_steps_at_end']:,.0f} | "
            f"{', '.join(r['stopped_by'])}"
        )  # fmt: skip
        lines.append(
            f"| {r['label']} | {fmt_ci(r['gain_at_ippo_cpu'])} | {r['cpu_s_at_reading']:.0f} | "
            f"{r['env_steps_at_reading']:,.0f} | {tail} |"
        )
    return [*lines, ""]
