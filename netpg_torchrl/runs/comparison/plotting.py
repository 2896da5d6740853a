"""The comparison's figure per env: team value vs env steps, wall-clock and CPU time, with CIs."""

from __future__ import annotations

import math
from pathlib import Path

__all__ = ["ALGO_COLOR", "plot_env"]

ALGO_COLOR = {"netpg": "C0", "ind": "C1", "ippo": "C2", "mappo": "C3"}
_REF_STYLE = {"random": ("gray", "--"), "optimal": ("k", ":"), "heuristic": ("purple", "-.")}


def plot_env(name: str, env: dict, path: Path) -> None:
    """Write ``path`` (PNG) from one env of :func:`~.summary.aggregate`'s output."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(17, 4.8), sharey=True)
    for ax, xkey, xlabel in (
        (axes[0], "env_steps", "environment steps per run"),
        (axes[1], "wall_s", "training wall-clock per run [s] (evaluation excluded)"),
        (axes[2], "cpu_s", "training CPU time per run [s] (1 thread)"),
    ):
        for algo, res in env["algorithms"].items():
            c = res["curve"]
            x = [p[xkey] for p in c]
            m = [p["mean"] for p in c]
            lo = [p["ci_low"] if math.isfinite(p["ci_low"]) else p["mean"] for p in c]
            hi = [p["ci_high"] if math.isfinite(p["ci_high"]) else p["mean"] for p in c]
            col = ALGO_COLOR.get(algo)
            ax.plot(x, m, marker="o", ms=3, color=col, label=f"{res['label']} (n={res['n_seeds']})")
            ax.fill_between(x, lo, hi, color=col, alpha=0.2)
        for key, ref in env["references"].items():
            if "mean" not in ref:
                continue
            col, ls = _REF_STYLE.get(key, ("k", "-"))
            ax.axhline(
                ref["mean"], color=col, ls=ls, lw=1, label=f"{ref['label']}: {ref['mean']:.3f}"
            )
        ax.set_xlabel(xlabel)
        ax.grid(alpha=0.3)
    # y-range from the means and the reference lines: a 3-seed t-band of a bimodal
    # algorithm (Ind) would otherwise squash every curve (bands are clipped, not hidden).
    ys = [p["mean"] for r in env["algorithms"].values() for p in r["curve"]]
    ys += [ref["mean"] for ref in env["references"].values() if "mean" in ref]
    if ys:
        lo, hi = min(ys), max(ys)
        pad = 0.2 * (hi - lo) + 1e-3
        axes[0].set_ylim(lo - pad, hi + pad)
    axes[0].set_ylabel("team value (discounted, Monte Carlo)")
    st = env["settings"]
    fig.suptitle(f"{name}: {st['env']}\n{st['eval']}; mean ± 95% CI over seeds", fontsize=9)
    axes[2].legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
