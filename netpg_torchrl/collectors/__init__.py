"""The two-horizon episodic collectors (Algorithm ``alg_est_PG``): synchronous and job-queue."""

from netpg_torchrl.collectors.horizons import check_gamma, sample_geometric
from netpg_torchrl.collectors.job_queue import JobQueueCollector
from netpg_torchrl.collectors.state import resolve_state_keys
from netpg_torchrl.collectors.truncation import (
    TRUNCATIONS,
    describe_time_limit,
    find_step_counters,
)
from netpg_torchrl.collectors.two_horizon import (
    ESTIMATORS,
    Estimator,
    TwoHorizonCollector,
    lanes_for,
)

__all__ = [
    "ESTIMATORS",
    "Estimator",
    "JobQueueCollector",
    "TRUNCATIONS",
    "TwoHorizonCollector",
    "check_gamma",
    "describe_time_limit",
    "find_step_counters",
    "lanes_for",
    "resolve_state_keys",
    "sample_geometric",
]
