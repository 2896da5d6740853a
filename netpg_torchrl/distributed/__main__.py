"""torchrun entry: ``torchrun --nproc-per-node N+1 -m netpg_torchrl.distributed --n-agents N ...``."""

from __future__ import annotations

import os
import sys

import torch

from netpg_torchrl.distributed.config import DecentralisedConfig
from netpg_torchrl.distributed.launch import run_rank


def main(argv: list[str] | None = None) -> int:
    cfg = DecentralisedConfig.from_args(argv)
    rank = int(os.environ.get("RANK", -1))
    world = int(os.environ.get("WORLD_SIZE", -1))
    if rank < 0 or world != cfg.world_size:
        print(
            f"netpg_torchrl.distributed needs WORLD_SIZE = n_agents + 1 = {cfg.world_size} ranks "
            f"(got RANK={rank}, WORLD_SIZE={world}): start it with torchrun --nproc-per-node "
            f"{cfg.world_size} -m netpg_torchrl.distributed ..., or use "
            "netpg_torchrl.distributed.launch(config) on one machine.",
            file=sys.stderr,
        )
        return 2
    logger = None
    if rank == 0 and cfg.log_dir:
        from torchrl.record.loggers import CSVLogger

        logger = CSVLogger("decentralised", log_dir=cfg.log_dir)
    try:
        out = run_rank(rank, cfg, logger=logger)
    except Exception as err:  # noqa: BLE001
        print(f"[rank {rank}] {type(err).__name__}: {err}", file=sys.stderr, flush=True)
        os._exit(1)  # pending gloo work must not keep the process alive
    if rank == 0 and out["metrics"] is not None:
        m, c = out["metrics"], out["comm"]
        last = {k: float(v[-1].mean()) for k, v in m.items()}
        print(f"[env] {cfg.n_iterations} iterations; last: {last}")
        per_it = {k: float(v.sum(-1).float().mean()) for k, v in c.items()}
        print(f"[env] per iteration, all agents: {per_it}")
        if out["disconnected_windows"]:
            print(
                f"[env] disconnected windows of the realised graph: {out['disconnected_windows']}"
            )
    torch.distributed.destroy_process_group()
    return 0


if __name__ == "__main__":
    sys.exit(main())
