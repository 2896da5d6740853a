"""A plain synchronous NetPG iteration, kept as the speed reference for ``throughput.py``.

This is the "straightforward implementation" of Algorithms ``alg_est_PG`` and
``alg_DFP``: the R replications of one configuration step together, with a Python loop
over time steps and the phases run one after the other (burn-in to the largest T1,
then the Q rollout to the largest T2, then the V rollout), the policy evaluated through
the library's :class:`CoupledCategoricalHead` and the gradient taken with autograd.
It computes the same estimator as the library, from the library's own pieces (the game
of :class:`NewsvendorParams`, :func:`~netpg_torchrl.functional.returns.estimate_return`,
:func:`~netpg_torchrl.functional.returns.gradient_scale`,
:func:`~netpg_torchrl.functional.schedule.step_size`): only the loop structure is its
own (tests compare the fused engine with the TorchRL pipeline; this file is only timed).
"""

from __future__ import annotations

import torch

from netpg_torchrl.collectors.horizons import check_gamma, sample_geometric
from netpg_torchrl.envs.newsvendor_math import NewsvendorParams, newsvendor_step
from netpg_torchrl.functional.returns import estimate_return, gradient_scale
from netpg_torchrl.functional.schedule import step_size
from netpg_torchrl.graphs import equal_neighbor_weights, graph_from_name
from netpg_torchrl.modules import (
    CoupledCategoricalHead,
    InventoryLinearFeatures,
    make_belief_copies,
)
from netpg_torchrl.modules.beliefs import paper_parameters
from netpg_torchrl.modules.coupled_categorical import sample_categorical
from netpg_torchrl.transforms import consensus_td


class SyncReference:
    """Synchronous advantage-estimator NetPG on the newsvendor game (benchmark only)."""

    def __init__(
        self,
        *,
        n_replications: int,
        n_agents: int = 5,
        gamma: float = 0.95,
        alpha0: float = 0.1,
        beta: float = 0.5,
        seed: int = 0,
    ):
        self.game = NewsvendorParams(n_agents=n_agents)
        self.R, self.N, self.gamma = n_replications, n_agents, check_gamma(gamma)
        self.alpha0, self.beta = alpha0, beta
        self.g = torch.Generator().manual_seed(seed)
        theta = paper_parameters(self.R, self.N, generator=self.g)
        self.head = CoupledCategoricalHead(
            make_belief_copies(theta, generator=self.g),
            features=InventoryLinearFeatures(),
            coupled=True,
        )
        self.graph = graph_from_name("tv_star", self.N)
        self.t = 0
        self.lane_steps = 0

    def _act(self, inv):
        with torch.no_grad():
            return sample_categorical(self.head.acting_logits(inv.unsqueeze(-1)), self.g)

    def _step(self, inv, phase, a):
        r, inv, phase = newsvendor_step(inv, phase, a, **self.game.step_kwargs())
        self.lane_steps += inv.shape[0]
        return r, inv, phase

    def _rollout_value(self, inv, phase, a0=None):
        """sum_{k=0}^{T2} gamma^{k/2} r_k from (inv, phase), one loop to the largest T2."""
        h = sample_geometric(self.gamma**0.5, (self.R,), generator=self.g)
        acc = torch.zeros(self.R)
        for k in range(int(h.max()) + 1):
            a = a0 if (k == 0 and a0 is not None) else self._act(inv)
            r, inv, phase = self._step(inv, phase, a)
            acc += torch.where(k <= h, self.gamma ** (k / 2) * r, 0.0)
        return acc

    def iteration(self) -> None:
        R, N = self.R, self.N
        t1 = sample_geometric(self.gamma, (R,), generator=self.g)
        inv = torch.full((R, N), float(self.game.initial_inventory))
        phase = torch.zeros(R, dtype=torch.long)
        s_inv, s_phase = inv.clone(), phase.clone()
        for t in range(int(t1.max()) + 1):
            a = self._act(inv)
            hit = t == t1
            s_inv = torch.where(hit.unsqueeze(-1), inv, s_inv)
            s_phase = torch.where(hit, phase, s_phase)
            a_t1 = a if t == 0 else torch.where(hit.unsqueeze(-1), a, a_t1)  # noqa: F821
            if t < int(t1.max()):
                _, inv, phase = self._step(inv, phase, a)
        q = self._rollout_value(s_inv, s_phase, a_t1)
        v = self._rollout_value(s_inv, s_phase)
        r_hat = gradient_scale(self.gamma) * estimate_return(
            "advantage", q_value=q, value=v, gamma=self.gamma
        )
        self.head.copies.zero_grad() if hasattr(self.head.copies, "zero_grad") else None
        for p in self.head.parameters():
            p.grad = None
        score = self.head.holder_log_prob_sum(s_inv.unsqueeze(-1), a_t1)
        (-(r_hat.unsqueeze(-1) * score).sum()).backward()
        self.t += 1
        with torch.no_grad():
            lr = step_size(self.alpha0, self.t, self.beta)
            for p in self.head.parameters():
                p -= lr * p.grad
            w = equal_neighbor_weights(self.graph.adjacency(self.t - 1)).unsqueeze(0)
            self.head.copies.update_(consensus_td(self.head.copies.data, w))
