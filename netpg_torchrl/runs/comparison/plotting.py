"""The comparison's figure per env: team value vs env steps, wall-clock and CPU time, per seed and mean."""

from __future__ import annotations

import math
from pathlib import Path

from netpg_torchrl.runs.comparison.summary import algo_rank

__all__ = ["ALGO_COLOR", "MIN_SEEDS_FOR_BAND", "algo_color", "feasible_max", "plot_env"]

ALGO_COLOR = {"netpg": "C0", "ind": "C1", "ippo": "C2", "mappo": "C3"}
#: Colours of the drop-in variants ``netpg_<name>``, in their sorted order.
_VARIANT_COLORS = ("C4", "C5", "C6", "C8", "C9", "#393b79", "#8c6d31", "#637939", "#e7298a",
                   "#1b9e77", "#a6761d", "#17becf")  # fmt: skip
_REF_STYLE = {"random": ("gray", "--"), "optimal": ("k", ":"), "heuristic": ("purple", "-.")}
#: Fewer seeds than this: no CI band, the seeds' own curves instead. With 3 seeds the
#: Student-t half-width is 2.48 s (t_{0.975,2} = 4.30 over sqrt(3)): for a bimodal
#: algorithm (one seed learns, two stall) it spans more than the feasible range.
MIN_SEEDS_FOR_BAND = 5
_AXES = (
    ("env_steps", "environment steps per run"),
    ("wall_s", "training wall-clock per run [s]"),
    ("cpu_s", "training CPU time per run [s]"),
)


def algo_color(algo: str, algorithms) -> str:
    """``algo``'s colour: :data:`ALGO_COLOR`, else the next variant colour (sorted names)."""
    if algo in ALGO_COLOR:
        return ALGO_COLOR[algo]
    variants = sorted(a for a in algorithms if a not in ALGO_COLOR)
    return _VARIANT_COLORS[variants.index(algo) % len(_VARIANT_COLORS)]


#: Time axes go logarithmic when the longest run's time is this many times the shortest's.
LOG_TIME_SPREAD = 8.0


def _spread(env: dict, xkey: str) -> float:
    ends = [r["curve"][-1][xkey] for r in env["algorithms"].values() if r.get("curve")]
    ends = [x for x in ends if x > 0]
    return max(ends) / min(ends) if ends else 1.0


def feasible_max(env: dict) -> float | None:
    """The largest team value any policy can reach (the exact optimum), where known."""
    ref = env["references"].get("optimal", {})
    return ref.get("mean")


#: The zoom panel's y-range: the optimum minus / plus these fractions of the random-to-
#: optimum gap (the newsvendor's target threshold is at 1% of it).
ZOOM_BELOW, ZOOM_ABOVE = 0.10, 0.01


def _thousands(x: float, _pos=None) -> str:
    """Tick label of an env-step axis: ``50k`` rather than ``50000`` (they collide at 4 panels)."""
    return f"{x / 1000:g}k" if x else "0"


def _zoom_window(env: dict) -> tuple[float, float] | None:
    """The zoom panel's y-range where the env has a reach target (newsvendor), else ``None``."""
    t = env.get("targets") or {}
    if not all(isinstance(t.get(k), float | int) for k in ("threshold", "optimum", "random")):
        return None
    gap = t["optimum"] - t["random"]
    return t["optimum"] - ZOOM_BELOW * gap, t["optimum"] + ZOOM_ABOVE * gap


def _plot_zoom(ax, env: dict, window: tuple[float, float]) -> None:
    """Each seed's curve (thin) and the mean (thick) vs env steps near the optimum, with the
    target's threshold and, where IPPO reaches it, the limit of 2x IPPO's env steps. No CI
    bands: zoomed in, the wide ones of the bimodal variants would cover the panel (they are
    in the left panel and in results.md)."""
    t = env["targets"]
    for algo in sorted(env["algorithms"], key=algo_rank):
        res = env["algorithms"][algo]
        col = algo_color(algo, env["algorithms"])
        for run in res.get("runs", []):
            pts = run["points"]
            ax.plot([p["env_steps"] for p in pts], [p["value"] for p in pts], color=col,
                    lw=0.7, alpha=0.45)  # fmt: skip
        c = res["curve"]
        ax.plot([p["env_steps"] for p in c], [p["mean"] for p in c], marker="o", ms=3, lw=1.8,
                color=col)  # fmt: skip
    ax.axhline(t["threshold"], color="k", lw=1.2, ls="-",
               label=f"target: mean >= {t['threshold']:.3f}")  # fmt: skip
    ax.axhline(t["optimum"], color="k", ls=":", lw=1)
    if t.get("limit_env_steps"):
        ax.axvline(t["limit_env_steps"], color="k", ls="--", lw=1.2,
                   label=f"target: within 2x IPPO's env steps ({t['limit_env_steps']:,.0f})")  # fmt: skip
    ax.set_ylim(*window)
    ax.xaxis.set_major_formatter(_thousands)
    ax.set_xlabel("environment steps per run (zoom near the optimum; no bands)")
    ax.set_ylabel("team value: seeds (thin), mean (thick)")
    ax.grid(alpha=0.3)


def plot_env(name: str, env: dict, path: Path):
    """Write ``path`` (PNG) from one env of :func:`~.summary.aggregate`'s output.

    Per algorithm: each seed's curve (thin) and the mean over seeds (thick, markers).
    A 95% CI band is drawn only with at least :data:`MIN_SEEDS_FOR_BAND` seeds, and
    clipped at the optimum (a team value cannot exceed it; the note says so). Where the
    env has a reach target (the newsvendor's), a fourth panel zooms in near the optimum
    with the target's threshold and env-step limit. The legend sits below the panels, off
    the data. Returns the (saved) Figure.
    """
    from matplotlib.figure import Figure  # no pyplot: no global backend state

    rows = -(-(len(env["algorithms"]) + len(env["references"])) // 3)  # legend rows
    zoom = _zoom_window(env)
    fig = Figure(figsize=(22 if zoom else 17, 5.0 + 0.22 * rows), layout="constrained")
    axes = list(fig.subplots(1, 4 if zoom else 3))
    for ax in axes[1:3]:
        ax.sharey(axes[0])
        ax.tick_params(labelleft=False)
    top = feasible_max(env)
    banded, seeds_only = [], []
    for ax, (xkey, xlabel) in zip(axes, _AXES):
        for algo in sorted(env["algorithms"], key=algo_rank):
            res = env["algorithms"][algo]
            col = algo_color(algo, env["algorithms"])
            for run in res.get("runs", []):
                pts = run["points"]
                ax.plot(
                    [p[xkey] for p in pts],
                    [p["value"] for p in pts],
                    color=col,
                    lw=0.7,
                    alpha=0.45,
                )
            c = res["curve"]
            x = [p[xkey] for p in c]
            m = [p["mean"] for p in c]
            n = res["n_seeds"]
            ax.plot(
                x, m, marker="o", ms=3.5, lw=2.0, color=col, label=f"{res['label']}, mean of {n}"
            )
            if n >= MIN_SEEDS_FOR_BAND:
                lo = [p["ci_low"] if math.isfinite(p["ci_low"]) else p["mean"] for p in c]
                hi = [p["ci_high"] if math.isfinite(p["ci_high"]) else p["mean"] for p in c]
                if top is not None:
                    hi = [min(h, top) for h in hi]
                ax.fill_between(x, lo, hi, color=col, alpha=0.15, lw=0)
            if xkey == "env_steps":
                (banded if n >= MIN_SEEDS_FOR_BAND else seeds_only).append(res["label"])
        for key, ref in env["references"].items():
            if "mean" not in ref:
                continue
            col, ls = _REF_STYLE.get(key, ("k", "-"))
            ax.axhline(
                ref["mean"], color=col, ls=ls, lw=1, label=f"{ref['label']}: {ref['mean']:.3f}"
            )
        if xkey != "env_steps" and _spread(env, xkey) > LOG_TIME_SPREAD:
            # one long run would squeeze the others against the axis: log time axis (the
            # start, at 0 s, is not drawn)
            ax.set_xscale("log", nonpositive="mask")
            xlabel += ", log scale"
        if xkey == "env_steps":
            ax.xaxis.set_major_formatter(_thousands)
        ax.set_xlabel(xlabel)
        ax.grid(alpha=0.3)
    # y-range: every seed's values and the reference lines
    ys = [
        p["value"]
        for r in env["algorithms"].values()
        for run in r.get("runs", [])
        for p in run["points"]
    ]
    ys += [p["mean"] for r in env["algorithms"].values() for p in r["curve"]]
    ys += [ref["mean"] for ref in env["references"].values() if "mean" in ref]
    if ys:
        lo, hi = min(ys), max(ys)
        pad = 0.06 * (hi - lo) + 1e-3
        axes[0].set_ylim(lo - pad, hi + pad)
    axes[0].set_ylabel("team value (discounted, Monte Carlo)")
    if zoom:
        _plot_zoom(axes[3], env, zoom)
    st = env["settings"]
    note = (
        "times: training only (evaluations excluded), 1 torch thread; NetPG/Ind: the whole "
        "batched trainer of R runs\nthin lines: each seed; thick: the mean over seeds"
    )
    if seeds_only:
        note += (
            f"; no CI band with fewer than {MIN_SEEDS_FOR_BAND} seeds (final 95% t-intervals "
            "in results.md)"
        )
    if banded:
        note += "; bands: 95% t-interval over seeds" + (
            ", clipped at the optimum (a team value cannot exceed it)" if top is not None else ""
        )
    fig.suptitle(f"{name}: {st['env']}\n{st['eval']}\n{note}", fontsize=9)
    handles, labels = axes[0].get_legend_handles_labels()
    if zoom:
        for h, lab in zip(*axes[3].get_legend_handles_labels(), strict=True):
            if lab not in labels:
                handles.append(h)
                labels.append(lab)
    # three columns fit the figure's width only for labels up to ~70 characters
    ncol = min(len(labels), 3 if max(map(len, labels), default=0) <= 70 else 2)
    fig.legend(handles, labels, loc="outside lower center", ncol=ncol, fontsize=8)
    fig.savefig(path, dpi=120)
    return fig
