"""The two-horizon episodic collector (Algorithm ``alg_est_PG``)."""

from netpg_torchrl.collectors.horizons import check_gamma, sample_geometric
from netpg_torchrl.collectors.two_horizon import (
    ESTIMATORS,
    Estimator,
    TwoHorizonCollector,
    lanes_for,
)

__all__ = [
    "ESTIMATORS",
    "Estimator",
    "TwoHorizonCollector",
    "check_gamma",
    "lanes_for",
    "sample_geometric",
]
