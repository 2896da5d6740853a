# ruff: noqa
# Scratch diagnosis script kept with its results (see results.md here); not part of the library or the test suite.
import json, sys
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

d = json.load(open(sys.argv[1]))
out = sys.argv[2]
rows = d["rows"]
R = len(rows[0]["cos"])
it = [r["it"] for r in rows]
fig, ax = plt.subplots(1, 4, figsize=(19, 5.0))
cols = plt.rcParams["axes.prop_cycle"].by_key()["color"]
for k in range(R):
    c = cols[k]
    ax[0].plot(
        it, [r["exact_norm"][k] for r in rows], "-", color=c, lw=1, label=f"run {k}: exact |grad|"
    )
    ax[0].plot(
        it,
        [r["err_norm"][k] for r in rows],
        ":",
        color=c,
        lw=1,
        label=f"run {k}: |estimate - exact|",
    )
    ax[1].plot(it, [r["snr"][k] for r in rows], "-", color=c, lw=0.8, label=f"run {k}")
    ax[2].plot(it, [max(r["max_abs_z"][k]) for r in rows], "-", color=c, lw=1, label=f"run {k}")
    g = [(r["it"], 100 * r["gap"][k]) for r in rows if "gap" in r]
    ax[3].plot([a for a, _ in g], [b for _, b in g], "-o", ms=2, color=c, lw=1, label=f"run {k}")
ax2 = ax[1].twinx()
ax2.step(it, [r["M"] for r in rows], where="post", color="k", lw=1.2, alpha=0.5)
ax2.set_yscale("log")
ax2.set_ylabel("samples per run M_t (black step)")
for a, yl, t in (
    (ax[0], "per-agent norm (mean over agents)", "exact gradient vs estimator error"),
    (ax[1], "SNR = |exact| / |estimate - exact| (per run)", "estimator SNR per iteration"),
    (ax[2], "largest |coupled logit z| over agents, states, actions", "saturation"),
    (ax[3], "Nash gap / uniform policy's gap (%)", "true-parameter policy's Nash gap"),
):
    a.set_xscale("log")
    a.set_xlabel("iteration")
    a.set_ylabel(yl)
    a.set_title(t, fontsize=10)
    a.grid(alpha=0.3, which="both")
ax[0].set_yscale("log")
ax[1].set_yscale("log")
ax[3].set_yscale("log")
ax[3].axhline(5, color="gray", ls="--", lw=0.8, label="5% target")
ax[0].legend(fontsize=6, ncol=2, loc="upper center", bbox_to_anchor=(0.5, -0.16))
ax[1].legend(fontsize=7)
ax[2].legend(fontsize=7)
ax[3].legend(fontsize=7)
s = d["settings"]
fig.suptitle(
    f"Coupled drop-in NetPG on the 8x2x4 MPG, the former example defaults (sync collector, alpha0={s['alpha0']}, beta={s['beta']}, {s['step_rule']}, M_1={s['warmup_samples']}, M={s['samples_per_run']}), R={s['replications']} runs",
    fontsize=10,
)
fig.tight_layout()
fig.savefig(out, dpi=100)
