"""Aggregation of trial records across seeds (``runs.stats.seed_ci``) and the Markdown report."""

from __future__ import annotations

import math

from netpg_torchrl.runs.comparison.settings import ComparisonSettings
from netpg_torchrl.runs.stats import seed_ci

__all__ = ["ALGO_LABEL", "ALGO_ORDER", "aggregate", "env_settings", "markdown", "summarize_algo"]

ALGO_LABEL = {
    "netpg": "NetPG (coupled, tv-star)",
    "ind": "Ind (independent PG)",
    "ippo": "IPPO",
    "mappo": "MAPPO",
}
#: Row order of the tables.
ALGO_ORDER = ["netpg", "ind", "ippo", "mappo"]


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
        "label": ALGO_LABEL.get(algo, algo),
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
    return envs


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
        rank = {a: i for i, a in enumerate(ALGO_ORDER)}
        for algo in sorted(env["algorithms"], key=lambda a: rank.get(a, 9)):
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
    return "\n".join(lines) + "\n"
