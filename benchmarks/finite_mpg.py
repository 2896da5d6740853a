"""Nash gap of drop-in NetPG on random finite Markov potential games (coupled and independent).

Runs :func:`examples.finite_mpg_netpg.train` (the example's own loop, same defaults:
``M_1 = 16384`` samples per run for the first 12 iterations, then
``M_t = max(4096, 16384 (t/12)^(-1.8))``, ``alpha0=2, beta=0.9`` normalised steps, the
job-queue collector with every run stepped together, and 40 consensus rounds per
iteration on the complete graph for coupled policies) on

* the main game, ``N=8, S=2, K=4`` (``--main-time`` CPU seconds per kind), and
* larger games (``--games``, ``--large-time`` CPU seconds per game and kind, with
  ``--large-extra`` flags for the example in those games only; default none: the same
  schedule as the main game, ``M_1 = 16384`` held 12 iterations, which costs 11-16 CPU s
  per coupled iteration and at most 1.6 GB per process on ``8x4x4`` and ``12x2x3``),

prints the gap as it goes, and writes to ``--out`` (default ``benchmarks/results/finite_mpg/``):

* ``history.csv``: one row per evaluation and run (game, kind, run, iteration, CPU and
  wall seconds, samples per run of that iteration, env steps per run, Nash gap /
  uniform policy's gap of the true-parameter and of the played policies);
* ``summary.json``: settings, uniform gaps, final gaps, when every run reached the
  target (CPU and wall seconds), load averages before and after each run;
* ``nash_gap.png``: the gap against iterations, env steps per run and CPU seconds for
  every game and kind (mean over runs, band: min to max over runs; ``--merge`` redraws
  it from earlier folders).

    python benchmarks/finite_mpg.py                                   # full: 600 CPU s per kind + larger games
    python benchmarks/finite_mpg.py --games --out benchmarks/results/finite_mpg/queue_plateau
                                                                      # the committed queue_plateau/ results
    python benchmarks/finite_mpg.py --main-time 0 --large-time 600 --jobs 2 \
        --out benchmarks/results/finite_mpg/large_queue_plateau --extra --eval-every 10
                                                                      # the committed larger games
    python benchmarks/finite_mpg.py --main-time 60 --large-time 20 --games 4x2x2   # smoke

Why coupled runs stayed above the target with the former defaults (the estimator's SNR
per iteration, the largest logit, and the non-Nash stationary point three of four runs
converged to) is measured in ``benchmarks/results/finite_mpg/diagnosis/`` (``results.md``
there, with its scripts); what changed since, in ``benchmarks/results/finite_mpg/queue_plateau/``.
The former ``--large-extra`` default, ``--warmup-samples 4096``, was chosen for the
synchronous collector (18 CPU s per coupled iteration at ``M = 4096``); with the
example's floor ``M = 4096`` it would now drop the 16384-sample plateau, the setting
that kept 8x2x4's coupled runs out of the non-Nash basin
(``benchmarks/results/finite_mpg/large_queue_plateau/results.md``).

The time limits are CPU seconds of the process that trains (``time.process_time``),
so that a shared machine's load does not change how much training a run gets; wall
seconds are recorded beside them. ``--jobs 1`` (default) runs one game at a time,
one torch thread.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from examples.finite_mpg_netpg import parse_args as example_args  # noqa: E402
from examples.finite_mpg_netpg import train  # noqa: E402

OUT = ROOT / "benchmarks" / "results" / "finite_mpg"


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument(
        "--main-time", type=float, default=600.0, help="CPU seconds per kind, N=8 S=2 K=4 (0: skip)"
    )
    p.add_argument(
        "--large-time", type=float, default=150.0, help="CPU seconds per larger game and kind"
    )
    p.add_argument(
        "--games", nargs="*", default=["8x4x4", "12x2x3"],
        help="larger games as NxSxK",
    )  # fmt: skip
    p.add_argument("--kinds", nargs="*", default=["coupled", "independent"])
    p.add_argument("--out", type=Path, default=OUT)
    p.add_argument(
        "--jobs", type=int, default=1, help="runs at once (processes of one thread each)"
    )
    p.add_argument(
        "--large-extra", default="",
        help="flags for the example in the larger games only (one string; default: none, the "
        "example's defaults as in the main game)",
    )  # fmt: skip
    p.add_argument(
        "--merge", nargs="*", type=Path, default=None,
        help="no training: combine earlier --out folders (history.csv + summary.json) into --out",
    )  # fmt: skip
    p.add_argument("--extra", nargs=argparse.REMAINDER, default=[], help="flags for the example")
    return p.parse_args(argv)


def run_one(n: int, s: int, k: int, kind: str, seconds: float, extra: list[str]) -> dict:
    print(f"=== {n}x{s}x{k} {kind}, {seconds:g} CPU s, extra flags {extra} ===", flush=True)
    flags = [
        "--n-agents", str(n), "--n-states", str(s), "--n-actions", str(k),
        "--time-limit", str(seconds), *(["--independent"] if kind == "independent" else []),
        *extra,
    ]  # fmt: skip
    args = example_args(flags)
    load0 = os.getloadavg()
    out = train(args)
    out["loadavg_before"], out["loadavg_after"] = load0, os.getloadavg()
    out["game"] = f"{n}x{s}x{k}"
    return out


def load_results(folder: Path) -> list[dict]:
    """The results of an earlier run, rebuilt from its ``summary.json`` and ``history.csv``."""
    summary = json.loads((folder / "summary.json").read_text())
    rows: dict[tuple, dict] = {}
    with (folder / "history.csv").open() as f:
        for rec in csv.DictReader(f):
            key = (rec["game"], rec["kind"], int(rec["iteration"]))
            row = rows.setdefault(key, {
                "iteration": int(rec["iteration"]), "cpu_s": float(rec["cpu_s"]),
                "wall_s": float(rec["wall_s"]), "samples_per_run": int(rec["samples_per_run"]),
                "env_steps_per_run": float(rec["env_steps_per_run"]), "gap_rel": [],
                "gap_rel_played": [],
            })  # fmt: skip
            row["gap_rel"].append(float(rec["gap_rel"]))
            row["gap_rel_played"].append(float(rec["gap_rel_played"]))
    out = []
    for entry in summary:
        mine = [
            r for (g, k, _), r in sorted(rows.items()) if g == entry["game"] and k == entry["kind"]
        ]
        out.append({
            "game": entry["game"], "settings": entry["settings"], "uniform_gap": entry["uniform_gap"],
            "reached": entry["reached_target"], "loadavg_before": entry["loadavg_before"],
            "loadavg_after": entry["loadavg_after"], "rows": mine,
        })  # fmt: skip
    return out


def write_csv(results: list[dict], path: Path) -> None:
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["game", "kind", "run", "iteration", "cpu_s", "wall_s", "samples_per_run",
                    "env_steps_per_run", "gap_rel", "gap_rel_played"])  # fmt: skip
        for res in results:
            kind = res["settings"]["kind"]
            for row in res["rows"]:
                for r, (g, gp) in enumerate(zip(row["gap_rel"], row["gap_rel_played"])):
                    w.writerow([res["game"], kind, r, row["iteration"], f"{row['cpu_s']:.2f}",
                                f"{row['wall_s']:.2f}", row["samples_per_run"],
                                f"{row['env_steps_per_run']:.0f}", f"{g:.6g}", f"{gp:.6g}"])  # fmt: skip


def plot(results: list[dict], path: Path) -> None:
    """Gap against iterations, env steps per run and CPU seconds, every game and kind.

    Line: mean over runs; band: min to max over runs (clipped to the axes' lower limit,
    the log scale has no 0). One colour per game and kind (dashed: independent); the
    legend sits below the panels, so it covers no data.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(16, 5.2))
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    styles = {"coupled": "-", "independent": "--"}
    curves = sorted({(r["game"], r["settings"]["kind"]) for r in results})
    gaps_all = torch.cat([
        torch.tensor([row["gap_rel"] for row in res["rows"]]).flatten() for res in results
    ]) * 100  # fmt: skip
    positive = gaps_all[gaps_all > 0]
    y_lo = float(positive.min()) / 1.5 if positive.numel() else 0.1
    y_hi = max(float(gaps_all.max()) * 1.5, 10.0)
    handles = []
    for res in results:
        kind, game = res["settings"]["kind"], res["game"]
        gaps = torch.tensor([row["gap_rel"] for row in res["rows"]]) * 100  # [T, R]
        mean, lo, hi = gaps.mean(-1), gaps.amin(-1).clamp_min(y_lo), gaps.amax(-1)
        color = colors[curves.index((game, kind)) % len(colors)]
        xs = (
            [row["iteration"] for row in res["rows"]],
            [row["env_steps_per_run"] for row in res["rows"]],
            [row["cpu_s"] for row in res["rows"]],
        )
        for ax, x in zip(axes, xs):
            (line,) = ax.plot(x, mean, styles.get(kind, "-"), color=color, lw=1.4)
            ax.fill_between(x, lo, hi, color=color, alpha=0.15, linewidth=0)
        line.set_label(f"{game} {kind} ({len(gaps[0])} runs)")
        handles.append(line)
    for ax, xlabel, title in (
        (axes[0], "iteration", "gap vs iterations"),
        (axes[1], "env steps per run (all lanes)", "gap vs env steps"),
        (axes[2], "CPU seconds of the training process", "gap vs CPU time"),
    ):
        ax.set_yscale("log")
        ax.set_ylim(y_lo, y_hi)
        ax.set_xlim(left=0)
        target = ax.axhline(5, color="gray", lw=0.8, ls=":", label="5% target")
        ax.set_xlabel(xlabel)
        ax.set_ylabel("Nash gap / uniform policy's gap (%)")
        ax.set_title(title, fontsize=10)
        ax.grid(alpha=0.3, which="both")
    fig.legend(
        handles=[*handles, target], loc="lower center", ncol=min(len(handles) + 1, 5),
        fontsize=8, frameon=False,
    )  # fmt: skip
    fig.suptitle(
        "Drop-in NetPG on random finite MPGs (N x S x K): true-parameter policy's exact Nash "
        "gap (line: mean over runs, band: min-max over runs)", fontsize=10,
    )  # fmt: skip
    fig.tight_layout(rect=(0, 0.07, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    plan = [
        (8, 2, 4, kind, args.main_time, args.extra) for kind in args.kinds if args.main_time > 0
    ]
    large_extra = [*args.large_extra.split(), *args.extra]
    for g in args.games:
        n, s, k = (int(x) for x in g.split("x"))
        plan += [(n, s, k, kind, args.large_time, large_extra) for kind in args.kinds]
    if args.merge is not None:
        results = [res for folder in args.merge for res in load_results(folder)]
    elif args.jobs > 1:
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(max_workers=args.jobs) as pool:
            futures = [pool.submit(run_one, *job) for job in plan]
            results = [f.result() for f in futures]  # in plan order
    else:
        results = [run_one(*job) for job in plan]
    write_csv(results, args.out / "history.csv")
    summary = []
    for res in results:
        final = res["rows"][-1]
        summary.append({
            "game": res["game"], "kind": res["settings"]["kind"],
            "uniform_gap": res["uniform_gap"], "iterations": final["iteration"],
            "cpu_s": final["cpu_s"], "wall_s": final["wall_s"],
            "env_steps_per_run": final["env_steps_per_run"],
            "final_gap_rel": final["gap_rel"], "final_gap_rel_played": final["gap_rel_played"],
            "reached_target": res["reached"], "loadavg_before": res["loadavg_before"],
            "loadavg_after": res["loadavg_after"], "settings": res["settings"],
        })  # fmt: skip
    (args.out / "summary.json").write_text(json.dumps(summary, indent=1))
    plot(results, args.out / "nash_gap.png")
    print(f"\n{'game':>8} {'kind':>12} {'iters':>6} {'cpu s':>6} {'wall s':>7} {'env steps/run':>14} "
          f"{'final gap mean':>15} {'max':>7} {'all <= target at (cpu)':>23}")  # fmt: skip
    for row in summary:
        g = torch.tensor(row["final_gap_rel"]) * 100
        hit = row["reached_target"]
        when = "-" if hit is None else f"{hit['cpu_s']:.0f} s (it. {hit['iteration']})"
        print(f"{row['game']:>8} {row['kind']:>12} {row['iterations']:6d} {row['cpu_s']:6.0f} "
              f"{row['wall_s']:7.0f} {row['env_steps_per_run']:14,.0f} {float(g.mean()):14.1f}% "
              f"{float(g.max()):6.1f}% {when:>23}")  # fmt: skip
    print(f"results: {args.out}")


if __name__ == "__main__":
    main()
