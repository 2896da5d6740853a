"""The pilots' table: ``python table.py a.json b.json ...`` (per-seed values at each evaluation)."""

from __future__ import annotations

import sys
from pathlib import Path

from analyze import load  # this folder (sys.path[0] when run as a script)

THRESHOLD = -0.204  # results.md: optimum - 0.01 (optimum - random)


def main():
    for f in map(Path, sys.argv[1:]):
        d = load(f)
        print(
            f"{f.name.removesuffix('.gz').removesuffix('.json')}: {' '.join(d['overrides']) or '(as committed)'}; seed {d.get('seed', 0)}; "
            f"CPU {d['cpu_train_s']:.0f} s training (5 runs), warm-up fits {d.get('warmup_fits')}"
        )
        reach = None
        for e in d["evals"]:
            ms = sum(e["env_steps"]) / len(e["env_steps"])
            mean = sum(e["value"]) / len(e["value"])
            if reach is None and mean >= THRESHOLD:
                reach = ms
            print(f"   {ms:8.0f}  mean {mean:7.3f} | " + " ".join(f"{v:7.3f}" for v in e["value"]))
        print(
            f"   mean reaches {THRESHOLD} at: {'not reached' if reach is None else f'{reach:,.0f}'}"
        )


if __name__ == "__main__":
    main()
