"""The numbers of results.md from this folder's summary.json and history.csv.

python benchmarks/results/finite_mpg/large_queue_plateau/table.py
"""

import csv
import json
from collections import defaultdict
from pathlib import Path

HERE = Path(__file__).resolve().parent
summary = json.loads((HERE / "summary.json").read_text())
rows = defaultdict(list)
with (HERE / "history.csv").open() as f:
    for r in csv.DictReader(f):
        rows[r["game"], r["kind"], int(r["iteration"])].append(r)


def at(game, kind, cpu):
    """The last evaluation at or before ``cpu`` CPU seconds: (iteration, cpu, gaps %)."""
    best = None
    for (g, k, it), rs in sorted(rows.items(), key=lambda kv: kv[0][2]):
        if g == game and k == kind and float(rs[0]["cpu_s"]) <= cpu:
            best = (it, float(rs[0]["cpu_s"]), [100 * float(r["gap_rel"]) for r in rs])
    return best


for e in summary:
    g, k = e["game"], e["kind"]
    final = [round(100 * x, 1) for x in e["final_gap_rel"]]
    hit = e["reached_target"]
    its = sorted(it for (gg, kk, it) in rows if gg == g and kk == k)
    after = [max(100 * float(r["gap_rel"]) for r in rows[g, k, it]) for it in its
             if hit is not None and it >= hit["iteration"]]  # fmt: skip
    print(f"{g} {k}: {e['cpu_s']:.0f} CPU s, {e['wall_s']:.0f} s wall, {e['iterations']} iterations, "
          f"{e['env_steps_per_run'] / 1e6:.1f} M env steps/run, final gap per run % {final}")  # fmt: skip
    if hit is None:
        print("   never every run <= 5%")
    else:
        print(f"   every run <= 5% after {hit['cpu_s']:.0f} CPU s ({hit['wall_s']:.0f} s wall), iteration "
              f"{hit['iteration']}, {hit['env_steps_per_run'] / 1e6:.1f} M env steps; max from there "
              f"{max(after):.1f}%")  # fmt: skip
    for cpu in (90, 200, 400):
        it, c, gaps = at(g, k, cpu)
        print(f"   at <= {cpu} CPU s (iteration {it}, {c:.0f} s): {[round(x, 1) for x in gaps]}")
    for it in (10, 20, 30, 50, 100):
        if (g, k, it) in rows:
            print(
                f"   iteration {it}: {[round(100 * float(r['gap_rel']), 1) for r in rows[g, k, it]]}"
            )
    print(f"   load before {[round(x, 1) for x in e['loadavg_before']]}, after "
          f"{[round(x, 1) for x in e['loadavg_after']]}")  # fmt: skip
