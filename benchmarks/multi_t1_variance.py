"""Gradient variance per env step of ``t1_draws = D``: now a view of ``estimator_variance.py``.

Superseded by ``benchmarks/estimator_variance.py``, which measures every estimator
option (``t1_draws``, ``samples_per_run``, the estimators, the learned baseline) through
the drop-in builder, with bootstrap standard errors, CPU seconds and the bias check.
This script keeps its command line and runs that benchmark on the finite game with the
``D`` options only:

    .venv/bin/python benchmarks/multi_t1_variance.py [--runs 8000] [--gamma 0.6 0.9]
        [--draws 1 2 4 8] [--estimators q advantage td] [--out DIR]

(results: ``benchmarks/results/estimator_variance/multi_t1/``).

What changed against this script's earlier numbers: it counted ``steps`` as the loop
length of one batch of *all* its 4000 runs (the slowest of 4000 samples sets every
lane's length), not of a training batch; ``estimator_variance.py`` charges each run the
``env_steps`` of a training batch of ``--train-runs`` runs (default 4), and prints the
lane-steps the samples use by themselves (``own``) next to it. Its ratios are against the
paper's estimator (advantage, D=1); divide by an estimator's own D=1 row for the earlier
per-estimator ratios.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import estimator_variance  # noqa: E402


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=None)
    parser.add_argument("--gamma", type=float, nargs="+", default=[0.6, 0.9], choices=[0.6, 0.9])
    parser.add_argument("--draws", type=int, nargs="+", default=[1, 2, 4, 8])
    parser.add_argument("--estimators", nargs="+", default=["q", "advantage", "td"],
                        choices=["q", "advantage", "td"])  # fmt: skip
    parser.add_argument("--points", nargs="+", default=["init"])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--out", type=Path, default=estimator_variance.OUT / "multi_t1")
    args = parser.parse_args(argv)
    options = [f"{e},D={d}" for e in args.estimators for d in args.draws]
    forward = ["--games", *(f"finite_g{g}" for g in args.gamma), "--options", *options,
               "--points", *args.points, "--out", str(args.out)]  # fmt: skip
    if args.runs is not None:
        forward += ["--runs", str(args.runs)]
    if args.quick:
        forward.append("--quick")
    return estimator_variance.main(forward)


if __name__ == "__main__":
    main()
