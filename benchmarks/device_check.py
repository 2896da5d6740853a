"""NetPG on an accelerator vs the CPU, in one process, in under 5 minutes.

    python benchmarks/device_check.py            # full: ~3-4.5 minutes
    python benchmarks/device_check.py --quick    # ~20-60 s (CPU-only machines too)

Measures, on the machine's accelerator (CUDA when ``torch.cuda.is_available()``) and on
the CPU in the same run:

* the fused engine (:class:`~netpg_torchrl.fused.FusedNewsvendorNetPG`) at 100, 1000 and
  10,000 replications;
* the TorchRL pipeline (:func:`~netpg_torchrl.trainers.make_newsvendor_netpg`:
  ``TwoHorizonCollector`` + ``NetPGLoss`` + ``NetPGTrainer``) at 100 and 1000;

all on the paper's setup (N = 5, coupled policies, time-varying star, advantage
estimator). For each: run-iterations per second (replications x NetPG iterations /
wall time), env steps per second (fused engine: the steps its jobs used), peak GPU
memory (``torch.cuda.max_memory_allocated``) and the process's peak RSS, and the
accelerator / CPU ratio per engine and size. On a GPU it also counts host syncs with
``torch.cuda.set_sync_debug_mode("warn")``: in the fused engine's per-step kernel (100
steps; expected 0), per ``run(1)`` of the fused engine and per pipeline iteration.

**Budgets.** Each measurement first runs one iteration (warm-up: CUDA context,
allocator, caches); if that took more than half of ``--budget`` seconds, it is the
measurement (1 iteration, marked ``"warmup_only": true``). Otherwise the fused engine
runs ``n`` more iterations in one ``run(n)`` call, ``n`` sized from the warm-up to fill
the budget (at most ``--max-iters``), and the pipeline steps until the budget is spent.
So the CPU's large sizes run fewer iterations: each row says how many. Once
``--total-budget`` seconds have passed, the remaining measurements are skipped (listed
in the JSON); a measurement that raises is recorded with its error and the rest go on.

The CPU side runs with ``--cpu-threads`` torch threads (default 1: the fused engine is
built for one core per process; the thread count is in the JSON). Writes a JSON
(``--out``, default ``benchmarks/results/device_check.json``) that names the card, the
torch / CUDA versions and the CPU, and prints a table.
"""

from __future__ import annotations

import argparse
import datetime as dt
import gc
import json
import os
import platform
import resource
import sys
import time
import traceback
import warnings
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

from netpg_torchrl.envs.newsvendor_math import check_device  # noqa: E402
from netpg_torchrl.fused import FusedNewsvendorNetPG, FusedRunSpec  # noqa: E402
from netpg_torchrl.graphs import graph_from_name  # noqa: E402
from netpg_torchrl.trainers.newsvendor import make_newsvendor_netpg  # noqa: E402

N_AGENTS = 5
ESTIMATOR = "advantage"


# ----------------------------------------------------------------------------- helpers
def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _reset_peak(device: torch.device) -> None:
    gc.collect()
    if device.type == "cuda":
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats(device)


def _peak_gpu_mb(device: torch.device) -> float | None:
    if device.type != "cuda":
        return None
    return torch.cuda.max_memory_allocated(device) / 2**20


def count_syncs(fn) -> int:
    """Host syncs that ``torch.cuda.set_sync_debug_mode("warn")`` reports while ``fn()`` runs."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        torch.cuda.set_sync_debug_mode("warn")
        try:
            fn()
        finally:
            torch.cuda.set_sync_debug_mode(0)
    return sum("synchroniz" in str(w.message).lower() for w in caught)


def make_fused(R: int, device: torch.device, seed: int = 0) -> FusedNewsvendorNetPG:
    spec = FusedRunSpec(
        "netpg", coupled=True, alpha0=0.1, graph=graph_from_name("tv_star", N_AGENTS, period=5)
    )
    return FusedNewsvendorNetPG(
        [spec], n_replications=R, estimator=ESTIMATOR, seed=seed, device=device
    )


def make_pipeline(R: int, device: torch.device, seed: int = 0):
    return make_newsvendor_netpg(
        n_agents=N_AGENTS, n_replications=R, estimator=ESTIMATOR, seed=seed, device=device
    )


# -------------------------------------------------------------------------- measurements
def measure_fused(R: int, device: torch.device, budget: float, max_iters: int) -> dict:
    _reset_peak(device)
    eng = make_fused(R, device)
    t = time.perf_counter()
    eng.run(1)
    _sync(device)
    first = time.perf_counter() - t
    if first > budget / 2:
        iters, wall, steps, warmup_only = 1, first, eng.lane_steps, True
    else:
        n = int(max(1, min(max_iters, (budget - first) / first)))
        steps0 = eng.lane_steps
        t = time.perf_counter()
        eng.run(n)
        _sync(device)
        iters, wall, steps, warmup_only = n, time.perf_counter() - t, eng.lane_steps - steps0, False
    row = {
        "engine": "fused",
        "device": str(device),
        "R": R,
        "iterations": iters,
        "warmup_only": warmup_only,
        "first_iteration_s": first,
        "wall_s": wall,
        "run_iterations_per_s": R * iters / wall,
        "env_steps_per_s": steps / wall,
        "peak_gpu_mb": _peak_gpu_mb(device),
        "peak_rss_mb": _peak_rss_mb(),
    }
    if device.type == "cuda":
        row["syncs_per_100_steps"] = count_syncs(lambda: [eng.step() for _ in range(100)])
        g0 = eng.global_steps
        row["syncs_per_run1"] = count_syncs(lambda: eng.run(1))
        row["global_steps_per_run1"] = eng.global_steps - g0
    return row


def measure_pipeline(R: int, device: torch.device, budget: float, max_iters: int) -> dict:
    _reset_peak(device)
    tr = make_pipeline(R, device)
    steps = 0
    t = time.perf_counter()
    m = tr.step()
    _sync(device)
    first = time.perf_counter() - t
    if first > budget / 2:
        iters, wall, warmup_only = 1, first, True
        steps = float(m["env_steps"].sum())
    else:
        iters, warmup_only = 0, False
        t = time.perf_counter()
        while iters < max_iters and time.perf_counter() - t < budget - first:
            m = tr.step()
            steps += float(m["env_steps"].sum())
            iters += 1
        _sync(device)
        wall = time.perf_counter() - t
    row = {
        "engine": "torchrl",
        "device": str(device),
        "R": R,
        "iterations": iters,
        "warmup_only": warmup_only,
        "first_iteration_s": first,
        "wall_s": wall,
        "run_iterations_per_s": R * iters / wall,
        "env_steps_per_s": steps / wall,
        "peak_gpu_mb": _peak_gpu_mb(device),
        "peak_rss_mb": _peak_rss_mb(),
    }
    if device.type == "cuda":
        row["syncs_per_iteration"] = count_syncs(tr.step)
    return row


# ---------------------------------------------------------------------------- reporting
def environment(accel: torch.device | None, cpu_threads: int) -> dict:
    info = {
        "torch": torch.__version__,
        "cuda": torch.version.cuda,
        "cudnn": torch.backends.cudnn.version() if torch.backends.cudnn.is_available() else None,
        "python": platform.python_version(),
        "cpu": {
            "processor": platform.processor() or platform.machine(),
            "cores": os.cpu_count(),
            "torch_threads": cpu_threads,
        },
        "accelerator": None,
    }
    if accel is not None and accel.type == "cuda":
        p = torch.cuda.get_device_properties(accel)
        info["accelerator"] = {
            "device": str(accel),
            "name": torch.cuda.get_device_name(accel),
            "capability": list(torch.cuda.get_device_capability(accel)),
            "total_memory_gb": p.total_memory / 2**30,
            "driver_cuda": torch.version.cuda,
        }
    return info


def ratios(rows: list[dict], accel: torch.device | None) -> list[dict]:
    if accel is None:
        return []
    by = {(r["engine"], r["device"], r["R"]): r for r in rows if "error" not in r}
    out = []
    for (engine, device, R), r in by.items():
        cpu = by.get((engine, "cpu", R))
        if device != "cpu" and cpu is not None:
            out.append(
                {
                    "engine": engine,
                    "R": R,
                    "accelerator_over_cpu": r["run_iterations_per_s"] / cpu["run_iterations_per_s"],
                }
            )
    return out


def table(rows: list[dict], ratio_rows: list[dict]) -> str:
    ratio = {(r["engine"], r["R"]): r["accelerator_over_cpu"] for r in ratio_rows}
    head = (
        f"{'engine':8s} {'device':7s} {'R':>6s} {'iters':>5s} {'wall s':>7s} "
        f"{'run-it/s':>11s} {'env-steps/s':>12s} {'GPU MiB':>8s} {'RSS MiB':>8s} {'x CPU':>7s}"
    )
    lines = [head, "-" * len(head)]
    for r in rows:
        if "error" in r:
            lines.append(f"{r['engine']:8s} {r['device']:7s} {r['R']:6d}  ERROR: {r['error']}")
            continue
        gpu = "-" if r["peak_gpu_mb"] is None else f"{r['peak_gpu_mb']:.0f}"
        x = ratio.get((r["engine"], r["R"])) if r["device"] != "cpu" else None
        it = f"{r['iterations']}{'*' if r['warmup_only'] else ''}"
        lines.append(
            f"{r['engine']:8s} {r['device']:7s} {r['R']:6d} {it:>5s} {r['wall_s']:7.2f} "
            f"{r['run_iterations_per_s']:11.1f} {r['env_steps_per_s']:12.0f} {gpu:>8s} "
            f"{r['peak_rss_mb']:8.0f} {'-' if x is None else f'{x:.1f}':>7s}"
        )
    lines.append("* one iteration only (the warm-up took more than half the budget)")
    return "\n".join(lines)


# --------------------------------------------------------------------------------- main
def _sizes(text: str) -> list[int]:
    try:
        sizes = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"sizes must be comma-separated ints, got {text!r}"
        ) from None
    if not sizes or min(sizes) < 1:
        raise argparse.ArgumentTypeError(f"sizes must be ints >= 1, got {text!r}")
    return sizes


def parse_args(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="small sizes and budgets (~20-60 s)")
    ap.add_argument(
        "--device",
        default="auto",
        help="accelerator: 'auto' (CUDA if any), 'cuda:1', or 'cpu' (CPU only)",
    )
    ap.add_argument(
        "--fused-sizes", type=_sizes, default=None, help="default 100,1000,10000 (quick: 100,1000)"
    )
    ap.add_argument(
        "--pipeline-sizes", type=_sizes, default=None, help="default 100,1000 (quick: 100)"
    )
    ap.add_argument(
        "--budget", type=float, default=None, help="seconds per measurement (default 12, quick 3)"
    )
    ap.add_argument(
        "--total-budget",
        type=float,
        default=None,
        help="skip what is left after this many seconds (default 240, quick 90)",
    )
    ap.add_argument("--max-iters", type=int, default=200, help="most iterations per measurement")
    ap.add_argument("--cpu-threads", type=int, default=1, help="torch threads of the CPU side")
    ap.add_argument(
        "--out", type=Path, default=ROOT / "benchmarks" / "results" / "device_check.json"
    )
    args = ap.parse_args(argv)
    q = args.quick
    args.fused_sizes = args.fused_sizes or ([100, 1000] if q else [100, 1000, 10_000])
    args.pipeline_sizes = args.pipeline_sizes or ([100] if q else [100, 1000])
    args.budget = args.budget if args.budget is not None else (3.0 if q else 12.0)
    args.total_budget = (
        args.total_budget if args.total_budget is not None else (90.0 if q else 240.0)
    )
    return args


def main(argv=None) -> dict:
    args = parse_args(argv)
    torch.set_num_threads(args.cpu_threads)
    start = time.perf_counter()
    dev = check_device(args.device, name="--device")
    accel = None if dev.type == "cpu" else dev
    note = (
        f"accelerator: {torch.cuda.get_device_name(accel)} ({accel})"
        if accel is not None and accel.type == "cuda"
        else ("accelerator: " + str(accel) if accel is not None else "no accelerator: CPU only")
    )
    print(note, flush=True)
    devices = ([accel] if accel is not None else []) + [torch.device("cpu")]
    plan = [("fused", R, d) for R in args.fused_sizes for d in devices]
    plan += [("torchrl", R, d) for R in args.pipeline_sizes for d in devices]
    rows, skipped = [], []
    for engine, R, d in plan:
        if time.perf_counter() - start > args.total_budget:
            skipped.append({"engine": engine, "device": str(d), "R": R})
            continue
        fn = measure_fused if engine == "fused" else measure_pipeline
        try:
            row = fn(R, d, args.budget, args.max_iters)
        except Exception as err:  # noqa: BLE001 -- recorded; the other measurements go on
            row = {
                "engine": engine,
                "device": str(d),
                "R": R,
                "error": f"{type(err).__name__}: {err}",
                "traceback": traceback.format_exc(limit=8),
            }
        rows.append(row)
        brief = (
            row.get("error")
            or f"{row['run_iterations_per_s']:.1f} run-it/s ({row['iterations']} it)"
        )
        print(f"  {engine:8s} {str(d):7s} R={R:<6d} {brief}", flush=True)
    ratio_rows = ratios(rows, accel)
    result = {
        "script": "benchmarks/device_check.py",
        "when_utc": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
        "note": note,
        "setup": {
            "n_agents": N_AGENTS,
            "estimator": ESTIMATOR,
            "policy": "coupled",
            "topology": "tv_star",
        },
        "args": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
        "environment": environment(accel, args.cpu_threads),
        "results": rows,
        "ratios": ratio_rows,
        "skipped_for_time": skipped,
        "total_wall_s": time.perf_counter() - start,
    }
    print()
    print(table(rows, ratio_rows))
    if skipped:
        print(f"skipped (past --total-budget={args.total_budget:.0f} s): {skipped}")
    print(f"total {result['total_wall_s']:.1f} s")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.out}")
    return result


if __name__ == "__main__":
    main()
