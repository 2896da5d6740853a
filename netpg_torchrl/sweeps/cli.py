"""The sweep command line.

    python -m netpg_torchrl.sweeps examples/sweeps/newsvendor_step_sizes.yaml --out runs/sweep
    python -m netpg_torchrl.sweeps sweep.yaml --out DIR --local --workers 2   # no Ray
    python -m netpg_torchrl.sweeps sweep.yaml --out DIR --address auto        # a Ray cluster

On a cluster: ``ray start --head --num-cpus N`` on the head node, ``ray start --address
<head>:6379`` on each worker node, then run the command on the head with ``--address
auto`` (or ``<head>:6379``). Run it again with the same ``--out`` to resume. Exit
status: 0 when every trial is done, 1 when some failed (the summary names them), 2
for a bad sweep file or option.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from netpg_torchrl.sweeps.runners import RayRunner, make_runner
from netpg_torchrl.sweeps.spec import SweepError, load_sweep
from netpg_torchrl.sweeps.sweep import run_sweep

__all__ = ["build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m netpg_torchrl.sweeps",
        description=__doc__.split("\n\n")[0],
        epilog=__doc__.split("\n\n", 1)[1],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("sweep", type=Path, help="the sweep file (YAML; see examples/sweeps/)")
    p.add_argument("--out", type=Path, required=True, help="output directory (resumable)")
    p.add_argument("--address", default=None, help="a running Ray cluster (host:port or auto)")
    p.add_argument("--local", action="store_true", help="a local process pool, no Ray")
    p.add_argument(
        "--workers",
        type=int,
        default=None,
        help="trials at once on this machine (local pool; local Ray's CPUs). Default: all cores "
        "for Ray, 1 for --local",
    )
    p.add_argument("--threads", type=int, default=1, help="torch threads (and Ray CPUs) per trial")
    return p


def main(argv: list[str] | None = None) -> int:
    p = build_parser()
    args = p.parse_args(argv)
    try:
        spec = load_sweep(args.sweep)
        runner = make_runner(local=args.local, address=args.address, workers=args.workers)
    except (SweepError, ValueError, ImportError) as err:
        p.error(str(err))
    if isinstance(runner, RayRunner):
        runner.cpus_per_task = float(args.threads)
    try:
        result = run_sweep(spec, args.out, runner, threads=args.threads)
    except SweepError as err:
        p.error(str(err))
    print(Path(result.files["markdown"]).read_text())
    print("wrote " + ", ".join(str(f) for f in result.files.values()))
    return 1 if result.failed else 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
