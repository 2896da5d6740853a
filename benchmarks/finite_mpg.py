"""Nash gap of drop-in NetPG on random finite Markov potential games (coupled and independent).

Runs :func:`examples.finite_mpg_netpg.train` (the example's own loop, same defaults) on

* the main game, ``N=8, S=2, K=4`` (``--main-time`` seconds per kind), and
* larger games (``--games``, ``--large-time`` seconds per game and kind),

and writes to ``benchmarks/results/finite_mpg/``:

* ``history.csv``: one row per evaluation and run (game, kind, run, iteration, wall
  seconds, env steps per run, Nash gap / uniform policy's gap, true-parameter and
  played policies);
* ``summary.json``: settings, uniform gaps, final gaps, when every run reached the target;
* ``nash_gap.png``: the gap against iterations and env steps for the main game, and
  against wall time for every game (mean over runs, band: min to max over runs).

    python benchmarks/finite_mpg.py                        # ~17 min on 2 cores (2 runs at once)
    python benchmarks/finite_mpg.py --main-time 60 --large-time 20 --games 4x2x2   # smoke

The committed results (``benchmarks/results/finite_mpg/``) came from

    python benchmarks/finite_mpg.py --games --out benchmarks/results/finite_mpg/beta0.75
    python benchmarks/finite_mpg.py --main-time 0 --out benchmarks/results/finite_mpg/beta0.75_large
    python benchmarks/finite_mpg.py --out benchmarks/results/finite_mpg/beta0.5 --extra --alpha0 1.0 --beta 0.5

(the example's defaults, ``alpha0=2, beta=0.75``; the last one is the earlier
``alpha0=1, beta=0.5`` setting, whose gaps wander back up: no Robbins-Monro).

Wall times depend on the machine's load: the summary records ``os.getloadavg()``
before and after each run; ``--jobs 2`` (default) runs two at once, one thread each.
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
        "--main-time", type=float, default=600.0, help="seconds per kind, N=8 S=2 K=4 (0: skip)"
    )
    p.add_argument(
        "--large-time", type=float, default=90.0, help="seconds per larger game and kind"
    )
    p.add_argument(
        "--games", nargs="*", default=["6x3x3", "8x4x4", "10x2x3"],
        help="larger games as NxSxK",
    )  # fmt: skip
    p.add_argument("--kinds", nargs="*", default=["coupled", "independent"])
    p.add_argument("--out", type=Path, default=OUT)
    p.add_argument(
        "--jobs", type=int, default=2, help="runs at once (processes of one thread each)"
    )
    p.add_argument("--extra", nargs=argparse.REMAINDER, default=[], help="flags for the example")
    return p.parse_args(argv)


def run_one(n: int, s: int, k: int, kind: str, seconds: float, extra: list[str]) -> dict:
    print(f"=== {n}x{s}x{k} {kind}, {seconds:g} s ===", flush=True)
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


def write_csv(results: list[dict], path: Path) -> None:
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["game", "kind", "run", "iteration", "wall_s", "env_steps_per_run",
                    "gap_rel", "gap_rel_played"])  # fmt: skip
        for res in results:
            kind = res["settings"]["kind"]
            for row in res["rows"]:
                for r, (g, gp) in enumerate(zip(row["gap_rel"], row["gap_rel_played"])):
                    w.writerow([res["game"], kind, r, row["iteration"], f"{row['wall_s']:.2f}",
                                f"{row['env_steps_per_run']:.0f}", f"{g:.6g}", f"{gp:.6g}"])  # fmt: skip


def plot(results: list[dict], path: Path, main_game: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(16, 4.6))
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    styles = {"coupled": "-", "independent": "--"}
    for idx, res in enumerate(results):
        kind, game = res["settings"]["kind"], res["game"]
        gaps = torch.tensor([row["gap_rel"] for row in res["rows"]]) * 100  # [T, R]
        mean, lo, hi = gaps.mean(-1), gaps.amin(-1), gaps.amax(-1)
        x_it = [row["iteration"] for row in res["rows"]]
        x_steps = [row["env_steps_per_run"] for row in res["rows"]]
        x_wall = [row["wall_s"] for row in res["rows"]]
        games = sorted({r["game"] for r in results})
        color = colors[games.index(game) % len(colors)]
        targets = [(axes[2], x_wall)]
        if game == main_game:
            targets = [(axes[0], x_it), (axes[1], x_steps), (axes[2], x_wall)]
        for ax, x in targets:
            ax.plot(x, mean, styles.get(kind, "-"), color=color, label=f"{game} {kind}")
            ax.fill_between(x, lo, hi, color=color, alpha=0.15, linewidth=0)
        del idx
    for ax, xlabel, title in (
        (axes[0], "iteration", f"N x S x K = {main_game}: gap vs iterations"),
        (axes[1], "env steps per run (all lanes)", f"{main_game}: gap vs env steps"),
        (axes[2], "wall seconds (shared 2-core machine)", "every game: gap vs wall time"),
    ):
        ax.set_yscale("log")
        ax.axhline(5, color="gray", lw=0.8, ls=":", label="5% target")
        ax.set_xlabel(xlabel)
        ax.set_ylabel("Nash gap / uniform policy's gap (%)")
        ax.set_title(title, fontsize=10)
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7)
    fig.suptitle(
        "Drop-in NetPG on random finite MPGs: true-parameter policy's exact Nash gap "
        "(line: mean over runs, band: min-max over runs)", fontsize=10,
    )  # fmt: skip
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    main_game = "8x2x4"
    plan = [(8, 2, 4, kind, args.main_time) for kind in args.kinds if args.main_time > 0]
    for g in args.games:
        n, s, k = (int(x) for x in g.split("x"))
        plan += [(n, s, k, kind, args.large_time) for kind in args.kinds]
    if args.jobs > 1:
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(max_workers=args.jobs) as pool:
            futures = [pool.submit(run_one, *job, args.extra) for job in plan]
            results = [f.result() for f in futures]  # in plan order
    else:
        results = [run_one(*job, args.extra) for job in plan]
    write_csv(results, args.out / "history.csv")
    summary = []
    for res in results:
        final = res["rows"][-1]
        summary.append({
            "game": res["game"], "kind": res["settings"]["kind"],
            "uniform_gap": res["uniform_gap"], "iterations": final["iteration"],
            "wall_s": final["wall_s"], "env_steps_per_run": final["env_steps_per_run"],
            "final_gap_rel": final["gap_rel"], "final_gap_rel_played": final["gap_rel_played"],
            "reached_target": res["reached"], "loadavg_before": res["loadavg_before"],
            "loadavg_after": res["loadavg_after"], "settings": res["settings"],
        })  # fmt: skip
    (args.out / "summary.json").write_text(json.dumps(summary, indent=1))
    plot(results, args.out / "nash_gap.png", main_game)
    print(f"\n{'game':>8} {'kind':>12} {'iters':>6} {'wall s':>7} {'env steps/run':>14} "
          f"{'final gap mean':>15} {'max':>7} {'all <= target at':>17}")  # fmt: skip
    for row in summary:
        g = torch.tensor(row["final_gap_rel"]) * 100
        hit = row["reached_target"]
        when = "-" if hit is None else f"{hit['wall_s']:.0f} s"
        print(f"{row['game']:>8} {row['kind']:>12} {row['iterations']:6d} {row['wall_s']:7.0f} "
              f"{row['env_steps_per_run']:14,.0f} {float(g.mean()):14.1f}% {float(g.max()):6.1f}% "
              f"{when:>17}")  # fmt: skip
    print(f"results: {args.out}")


if __name__ == "__main__":
    main()
