"""Networked policy gradient play on the newsvendor game (the seed paper's Section V).

The paper's setup -- N = 5 agents, gamma = 0.95, theta ~ N(0, 0.3^2), an undirected
time-varying star (its edges dealt over 5 iterations), the advantage estimator
(eq. ``eq_r_info_1``), coupled mellowmax policies and alpha_t = alpha_0 / sqrt(t) --
with R replications run as one batch. The defaults (20 replications x 300
iterations) take about 70 s on a quiet 2-core CPU (measured); the paper's figure
uses ``--replications 100 --iterations 2000``.

    python examples/newsvendor_netpg.py                      # W&B offline + CSV
    python examples/newsvendor_netpg.py --estimator td --policy independent
    python examples/newsvendor_netpg.py --config sweep.yaml --seed 3
    python examples/newsvendor_netpg.py --resume --output-dir runs/...   # after Ctrl-C
    python examples/newsvendor_netpg.py --overwrite          # redo a run, replacing its results

Writes into ``--output-dir`` (default ``runs/<exp_name>``): ``config.yaml/json``,
``metrics.csv`` (per iteration: replication mean and 95% band of every metric),
``metrics_replications.csv``, ``metrics.pt``, ``metrics.png`` (reward, gradient
norm and belief error; EMA smoothing with rate 0.05 as in the paper, 95% bands
over replications), ``checkpoint.pt`` and the offline W&B run (``wandb sync`` it).
Ctrl-C / SIGTERM saves a checkpoint and exits with 128 + signal; ``--resume
--output-dir <dir>`` alone continues bit-identically with the saved config (add
``--iterations N`` to continue up to N). A new run refuses a directory that holds
results unless ``--overwrite`` is given. ``--backend fused`` runs the fast engine
instead (named ``..._fused_s<seed>``; the whole run in one go: Ctrl-C keeps the
metrics so far, but there are no checkpoints and no ``--resume``). Errors in flags,
``--config`` files, ``--output-dir`` or ``--resume`` exit with status 2 and a
one-line message; a run that turns NaN/inf exits with status 1. All logic lives in
``netpg_torchrl.runs``: the run loop in ``runs.experiment``, the two engines behind
it in ``runs.backends``.
"""

from __future__ import annotations

import os
import sys

import torch

from netpg_torchrl.runs.config import RunSetupError, parse_args
from netpg_torchrl.runs.experiment import run_experiment
from netpg_torchrl.runs.guards import NonFiniteError

#: Smaller than the paper's 100 x 2000 so that the example runs in minutes on a laptop CPU.
EXAMPLE_DEFAULTS = {"n_replications": 20, "n_iterations": 300}


def main(argv: list[str] | None = None) -> int:
    # One intra-op thread: the tensors are tiny, and thread hand-offs cost more than
    # they save (measured 10-20x faster than 2 threads on a 2-core machine).
    torch.set_num_threads(1)
    cfg = parse_args(argv, defaults=EXAMPLE_DEFAULTS, description=__doc__.split("\n\n")[0])
    prog = os.path.basename(sys.argv[0]) or "newsvendor_netpg.py"
    try:
        result = run_experiment(cfg)
    except RunSetupError as err:  # bad --output-dir, used directory, resume: as argparse does
        print(f"{prog}: error: {' '.join(str(err).split())}", file=sys.stderr)
        return 2
    except NonFiniteError as err:
        print(f"{prog}: {err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:  # a second Ctrl-C: stop at once, without saving
        print(f"{prog}: interrupted twice; stopped without saving.", file=sys.stderr)
        return 130
    print(result.report())
    return result.exit_code


if __name__ == "__main__":
    sys.exit(main())
