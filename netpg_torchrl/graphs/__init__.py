"""Communication graphs (Assumption ``as_connect``), consensus weights (``as_com_weights``)
and their neighbour lists."""

from __future__ import annotations

from netpg_torchrl.graphs.neighbors import (
    NeighborTable,
    dense_weights,
    max_support,
    neighbor_table,
)
from netpg_torchrl.graphs.topologies import (
    GRAPH_NAMES,
    CommunicationGraph,
    ErdosRenyiGraph,
    SequenceGraph,
    StaticGraph,
    complete_adjacency,
    complete_graph,
    graph_from_name,
    ring_adjacency,
    ring_graph,
    round_robin_split,
    star_adjacency,
    star_graph,
    time_varying_ring,
    time_varying_star,
)
from netpg_torchrl.graphs.validation import check_connectivity, count_components, is_connected
from netpg_torchrl.graphs.weights import (
    WEIGHT_NAMES,
    WeightRule,
    check_weights,
    equal_neighbor_weights,
    metropolis_hastings_weights,
    weights_from_name,
)

__all__ = [
    "GRAPH_NAMES",
    "WEIGHT_NAMES",
    "CommunicationGraph",
    "ErdosRenyiGraph",
    "NeighborTable",
    "SequenceGraph",
    "StaticGraph",
    "WeightRule",
    "check_connectivity",
    "check_weights",
    "complete_adjacency",
    "complete_graph",
    "count_components",
    "dense_weights",
    "equal_neighbor_weights",
    "graph_from_name",
    "is_connected",
    "max_support",
    "metropolis_hastings_weights",
    "neighbor_table",
    "ring_adjacency",
    "ring_graph",
    "round_robin_split",
    "star_adjacency",
    "star_graph",
    "time_varying_ring",
    "time_varying_star",
    "weights_from_name",
]
