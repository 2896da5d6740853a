"""Summaries of ``diagnose.py``'s records: ``python analyze.py <name>.json [--rep 3] [--every 10]``."""

from __future__ import annotations

import argparse
import gzip
import json
import statistics as st
from pathlib import Path


def pct(xs, q):
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(q * len(xs)))]


def load(path: Path) -> dict:
    """A ``diagnose.py`` record (``.json.gz``, or plain ``.json``)."""
    if path.suffix == ".gz":
        with gzip.open(path, "rt") as f:
            return json.load(f)
    return json.loads(path.read_text())


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("file", type=Path)
    ap.add_argument("--rep", type=int, default=None)
    ap.add_argument("--every", type=int, default=10)
    ap.add_argument("--upto", type=int, default=10**9)
    args = ap.parse_args()
    d = load(args.file)
    print("evals (mean env steps: values):")
    for e in d["evals"]:
        ms = sum(e["env_steps"]) / len(e["env_steps"])
        print(f"  {ms:8.0f}: " + " ".join(f"{v:7.3f}" for v in e["value"]))
    print("per-run raw per-agent gradient norms (all agents, all iterations <= --upto):")
    for r, rows in enumerate(d["rows"]):
        rows = [x for x in rows if x["it"] <= args.upto]
        g = [v for x in rows for v in x["grad_norm"]]
        step = [x["alpha"] * v for x in rows for v in x["grad_norm"]]
        print(
            f"  rep {r}: n={len(g)} median {st.median(g):.3f} p90 {pct(g, 0.9):.3f} "
            f"p99 {pct(g, 0.99):.3f} max {max(g):.3f} | step len alpha*|g| median "
            f"{st.median(step):.4f} p99 {pct(step, 0.99):.4f} max {max(step):.4f}"
        )
    g = [v for rows in d["rows"] for x in rows if x["it"] <= args.upto for v in x["grad_norm"]]
    print(
        f"  pooled: median {st.median(g):.3f} p75 {pct(g, 0.75):.3f} p90 {pct(g, 0.9):.3f} "
        f"p95 {pct(g, 0.95):.3f} p99 {pct(g, 0.99):.3f} max {max(g):.3f}"
    )
    reps = [args.rep] if args.rep is not None else range(len(d["rows"]))
    for r in reps:
        print(
            f"rep {r}: it env_steps alpha | grad norms per agent | maxp per agent | "
            "entropy | resid var_q | best action at s=1 per phase (rows=phase)"
        )
        for x in d["rows"][r]:
            if x["it"] > args.upto or (x["it"] % args.every and x["it"] > 12):
                continue
            bl = f"{x.get('resid', float('nan')):7.3f} {x.get('var_q', float('nan')):7.3f}"
            best = "".join(str(b) for row in x["best"] for b in row)
            print(
                f"  {x['it']:4d} {x['env_steps']:7.0f} {x['alpha']:.4f} | "
                + " ".join(f"{v:6.2f}" for v in x["grad_norm"])
                + " | "
                + " ".join(f"{v:.2f}" for v in x["maxp"])
                + " | "
                + " ".join(f"{v:.2f}" for v in x["entropy"])
                + f" | {bl} | "
                + " ".join(best[i : i + 5] for i in range(0, 25, 5))
            )


if __name__ == "__main__":
    main()
