"""The fused engine: NetPG on the newsvendor game for many runs at once, for throughput.

* :mod:`~netpg_torchrl.fused.engine` -- :class:`FusedNewsvendorNetPG` and :class:`FusedRunSpec`;
* :mod:`~netpg_torchrl.fused.kernels` -- the pure per-step math (sampling, one slot step,
  one update);
* :mod:`~netpg_torchrl.fused.queue` -- the job queue and slot scheduler (no math);
* :mod:`~netpg_torchrl.fused.state` -- the state as named tuples of batch-last tensors.

The equations themselves live in :mod:`netpg_torchrl.functional`.
"""

from netpg_torchrl.fused.engine import FusedNewsvendorNetPG, FusedRunSpec
from netpg_torchrl.fused.kernels import UpdateResult
from netpg_torchrl.fused.queue import JobQueue
from netpg_torchrl.fused.state import RunState, SamplingTables, SlotState

__all__ = [
    "FusedNewsvendorNetPG",
    "FusedRunSpec",
    "JobQueue",
    "RunState",
    "SamplingTables",
    "SlotState",
    "UpdateResult",
]
