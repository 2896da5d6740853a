"""Lost links and the realised graph: which edges of ``G_t`` carried a message, and whether windows stay connected."""

from __future__ import annotations

import warnings

import torch

from netpg_torchrl.distributed.comm import dropped_links
from netpg_torchrl.graphs import CommunicationGraph
from netpg_torchrl.graphs.validation import count_components

__all__ = ["RealisedGraph"]


class RealisedGraph:
    """``G_t`` minus the links lost at ``t``, and the check of Assumption ``as_connect`` on it.

    Every rank can build one (the loss draw is a function of ``(seed, t)``), so the
    agents agree on the realised edges without talking; the env rank also watches
    the windows: when the union of the realised edges over ``window`` consecutive
    steps is disconnected it warns once, naming the window, as
    :func:`~netpg_torchrl.graphs.check_connectivity` does, and records every such window.
    """

    def __init__(
        self, graph: CommunicationGraph, *, link_drop: float, seed: int, window: int | None = None
    ):
        self.graph, self.link_drop, self.seed = graph, float(link_drop), int(seed)
        self.window = int(window or graph.window or 1)
        self.disconnected: list[tuple[int, int, int]] = []
        self._recent: list[torch.Tensor] = []

    def adjacency(self, t: int) -> tuple[torch.Tensor, torch.Tensor]:
        """``(A_t, realised A_t)``, bool ``[N, N]``."""
        adj = self.graph.adjacency(t)
        return adj, adj & ~dropped_links(self.graph.n_agents, self.link_drop, self.seed, t)

    def observe(self, t: int) -> torch.Tensor:
        """The realised adjacency at ``t``; warns when the window ending at ``t`` is disconnected."""
        _, adj = self.adjacency(t)
        self._recent = [*self._recent[-(self.window - 1) :], adj] if self.window > 1 else [adj]
        if len(self._recent) == self.window:
            k = int(count_components(torch.stack(self._recent).any(0)))
            if k != 1:
                a, b = t - self.window + 1, t
                self.disconnected.append((a, b, k))
                if len(self.disconnected) == 1:
                    warnings.warn(
                        f"Assumption 1 (as_connect) fails on the realised graph {self.graph.name!r} "
                        f"with link_drop={self.link_drop}: the union of edges over steps {a}..{b} has "
                        f"{k} connected components (needs 1); beliefs may not converge. Lower "
                        "link_drop or use a longer window (later windows are only counted).",
                        RuntimeWarning,
                        stacklevel=2,
                    )
        return adj
