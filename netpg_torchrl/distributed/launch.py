"""Start a decentralised run: one rank per process, via torchrun or ``torch.multiprocessing`` spawn."""

from __future__ import annotations

import datetime
import os
import socket
import tempfile
import time
import traceback
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from netpg_torchrl.distributed.comm import Communicator, make_groups
from netpg_torchrl.distributed.config import DecentralisedConfig

__all__ = ["DecentralisedResult", "free_port", "launch", "run_rank"]


def free_port() -> int:
    """A TCP port that was free a moment ago on 127.0.0.1."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _peak_rss_mb() -> float:
    """This process's peak resident memory so far (MiB)."""
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _device(cfg: DecentralisedConfig) -> torch.device:
    if cfg.backend == "nccl":
        return torch.device(
            "cuda", int(os.environ.get("LOCAL_RANK", 0)) % torch.cuda.device_count()
        )
    return torch.device("cpu")


def run_rank(
    rank: int,
    cfg: DecentralisedConfig | Sequence[DecentralisedConfig],
    *,
    init_method: str = "env://",
    instrument: bool = False,
    logger=None,
) -> dict[str, Any] | list[dict[str, Any]]:
    """Run rank ``rank`` (0: the env, ``i + 1``: agent ``i``) to the end; returns its result.

    A sequence of configurations (same ``n_agents``) runs them one after the other in
    this process group (one start-up for many short runs); the result is then a list.
    """
    from netpg_torchrl.distributed.roles import AgentRank, EnvRank

    cfgs = [cfg] if isinstance(cfg, DecentralisedConfig) else list(cfg)
    if len({c.world_size for c in cfgs}) != 1 or len({c.backend for c in cfgs}) != 1:
        raise ValueError(
            "configurations run in one process group need the same n_agents and backend."
        )
    first = cfgs[0]
    torch.set_num_threads(1)
    dist.init_process_group(
        first.backend,
        init_method=init_method,
        rank=rank,
        world_size=first.world_size,
        timeout=datetime.timedelta(seconds=max(120.0, 4 * max(c.peer_timeout for c in cfgs))),
    )
    groups = make_groups(rank, first.world_size)
    outs = []
    for c in cfgs:
        comm = Communicator(
            rank,
            c.world_size,
            peer_timeout=c.peer_timeout,
            device=_device(c),
            instrument=instrument,
        )
        comm.use_groups(groups)
        role = EnvRank(c, comm, logger=logger) if rank == 0 else AgentRank(c, comm, rank - 1)
        out = role.run()
        out["peak_rss_mb"] = _peak_rss_mb()
        if instrument:
            out["log"] = comm.log
            out["theta_log"] = getattr(role, "theta_log", None)
        outs.append(out)
    return outs[0] if isinstance(cfg, DecentralisedConfig) else outs


def _worker(rank: int, cfg, init_method: str, out_dir: str, instrument: bool):
    path = Path(out_dir) / f"rank{rank}.pt"
    try:
        out = run_rank(rank, cfg, init_method=init_method, instrument=instrument)
        torch.save({"ok": True, "result": out}, path)
        dist.destroy_process_group()
    except BaseException as err:  # noqa: BLE001  (report every failure to the launcher)
        torch.save(
            {"ok": False, "error": f"{type(err).__name__}: {err}", "trace": traceback.format_exc()},
            path,
        )
        os._exit(1)  # pending gloo work must not keep this process alive


@dataclass
class DecentralisedResult:
    """What :func:`launch` returns.

    Attributes:
        metrics: ``[T, R]`` TensorDict of :data:`~netpg_torchrl.functional.metrics.METRICS`.
        comm: ``[T, N]`` messages / bytes per channel and dropped links, per agent and iteration.
        errors: rank -> error message of every rank that failed.
        exit_times: rank -> seconds from start until the process ended.
        results: rank -> that rank's full result (instrument logs, final rows).
    """

    metrics: Any
    comm: Any
    errors: dict[int, str]
    exitcodes: dict[int, int | None]
    exit_times: dict[int, float]
    results: dict[int, dict] = field(default_factory=dict)
    disconnected_windows: list = field(default_factory=list)


def launch(
    cfg: DecentralisedConfig | Sequence[DecentralisedConfig],
    *,
    timeout: float = 300.0,
    instrument: bool = False,
) -> DecentralisedResult | list[DecentralisedResult]:
    """Spawn the ``N + 1`` ranks on this machine (gloo over 127.0.0.1) and wait for all of them.

    No process outlives this call: ranks still running after ``timeout`` seconds are
    killed (and reported as such in ``errors``). A sequence of configurations runs
    them one after the other in the same processes and returns one result each.
    """
    single = isinstance(cfg, DecentralisedConfig)
    cfgs = [cfg] if single else list(cfg)
    ctx = mp.get_context("spawn")
    init = f"tcp://127.0.0.1:{free_port()}"
    with tempfile.TemporaryDirectory(prefix="netpg_dist_") as out_dir:
        procs = [
            ctx.Process(target=_worker, args=(r, cfgs, init, out_dir, instrument), daemon=True)
            for r in range(cfgs[0].world_size)
        ]
        start = time.monotonic()
        for p in procs:
            p.start()
        ended: dict[int, float] = {}
        deadline = start + timeout
        grace = 4 * max(c.peer_timeout for c in cfgs) + 5.0
        while len(ended) < len(procs) and time.monotonic() < deadline:
            for r, p in enumerate(procs):
                if r not in ended and not p.is_alive():
                    ended[r] = time.monotonic() - start
                    if p.exitcode != 0:  # a failure: the others get the failure bound, then go
                        deadline = min(deadline, time.monotonic() + grace)
            time.sleep(0.05)
        errors: dict[int, str] = {}
        for r, p in enumerate(procs):
            if p.is_alive():
                p.kill()
                errors[r] = "still running: killed by the launcher"
            p.join(5)
        results: dict[int, list] = {}
        for r in range(len(procs)):
            f = Path(out_dir) / f"rank{r}.pt"
            if not f.exists():
                errors.setdefault(
                    r, f"rank {r} ended without a result (exit code {procs[r].exitcode})"
                )
                continue
            rec = torch.load(f, weights_only=False)
            if rec["ok"]:
                results[r] = rec["result"]
            else:
                errors.setdefault(r, rec["error"])
        out = []
        for k in range(len(cfgs)):
            ranks = {r: v[k] for r, v in results.items()}
            env = ranks.get(0, {})
            out.append(
                DecentralisedResult(
                    metrics=env.get("metrics"),
                    comm=env.get("comm"),
                    errors=errors,
                    exitcodes={r: p.exitcode for r, p in enumerate(procs)},
                    exit_times=ended,
                    results=ranks,
                    disconnected_windows=env.get("disconnected_windows", []),
                )
            )
        return out[0] if single else out
