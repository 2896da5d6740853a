"""Tables of the balance pilots from their JSON records (``results.md`` is written from these).

python benchmarks/results/baselines/balance_pilots/summarise.py
"""

from __future__ import annotations

import json
from pathlib import Path

from netpg_torchrl.runs.stats import seed_ci

HERE = Path(__file__).resolve().parent
RANDOM, BAR = -0.595, 1.26


def fmt(c: dict) -> str:
    return f"{c['mean']:+.2f} [{c['ci_low']:+.2f}, {c['ci_high']:+.2f}]"


def records() -> dict[str, dict[int, dict]]:
    out: dict[str, dict[int, dict]] = {}
    for path in sorted(HERE.glob("pilots*.json")):
        for name, rec in json.loads(path.read_text()).items():
            out.setdefault(name.split("@")[0], {})[int(rec.get("engine_seed", 0))] = rec
    return out


def gains(rec: dict) -> tuple[list[float], list[float]]:
    """Per-run gains over random at the CPU mark and at the end."""
    at = [next((p for p in c if p["cpu_s"] >= rec["mark_s"]), c[-1]) for c in rec["curve"]]
    return [p["value"] - RANDOM for p in at], [c[-1]["value"] - RANDOM for c in rec["curve"]]


def main() -> None:
    recs = records()
    print(
        "| pilot | engine seed | gain at 25 CPU s [95% CI] | CPU s | env steps / run | it. | "
        "gain at end [95% CI] | CPU s / env steps at end | wall, load |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for name, by_seed in recs.items():
        for seed, r in sorted(by_seed.items()):
            print(
                f"| `{name}` | {seed} | {fmt(r['gain_at_mark'])} | {r['cpu_at_mark']:.1f} | "
                f"{r['env_steps_at_mark']:,.0f} | {r['iteration_at_mark']} | "
                f"{fmt(r['gain_final'])} | {r['cpu_final']:.1f} / {r['env_steps_final']:,.0f} | "
                f"{r['wall_s']:.0f} s, {r['loadavg_start'][0]:.1f}-{r['loadavg_end'][0]:.1f} |"
            )
    print()
    print(
        "| pilot | engine seeds | runs | gain at 25 CPU s, pooled [95% CI] | runs >= +1.26 | "
        "runs < 0 | gain at end, pooled |"
    )
    print("|---|---|---|---|---|---|---|")
    for name, by_seed in recs.items():
        if len(by_seed) < 2:
            continue
        for label, seeds in (
            ("all", sorted(by_seed)),
            ("fresh (not 0)", sorted(set(by_seed) - {0})),
        ):
            m, f = [], []
            for s in seeds:
                a, b = gains(by_seed[s])
                m += a
                f += b
            print(
                f"| `{name}` | {label}: {seeds} | {len(m)} | {fmt(seed_ci(m))} | "
                f"{sum(x >= BAR for x in m)} | {sum(x < 0 for x in m)} | {fmt(seed_ci(f))} |"
            )


if __name__ == "__main__":
    main()
