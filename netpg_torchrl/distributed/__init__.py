"""Decentralised NetPG: every agent its own process, beliefs exchanged only with graph neighbours.

Rank 0 is the environment; rank ``i + 1`` is agent ``i``. See the README section
"Decentralised runs" and :func:`launch` (one machine) or ``python -m netpg_torchrl.distributed``
under torchrun.
"""

from netpg_torchrl.distributed.comm import Communicator, PeerFailure, dropped_links
from netpg_torchrl.distributed.config import DecentralisedConfig
from netpg_torchrl.distributed.launch import DecentralisedResult, launch, run_rank

__all__ = [
    "Communicator",
    "DecentralisedConfig",
    "DecentralisedResult",
    "PeerFailure",
    "dropped_links",
    "launch",
    "run_rank",
]
