"""The decentralised runtime against the single-process trainer, its messages, and its faults.

Every test spawns its ranks (gloo on 127.0.0.1, a fresh port) inside the test, with
a hard timeout; the launcher kills any rank still alive at the end. One launch runs
several configurations in the same processes, so the start-up (importing torch in
N + 1 processes) is paid once.
"""

from __future__ import annotations

import dataclasses
import os
import warnings

import pytest
import torch

from netpg_torchrl.distributed import DecentralisedConfig, launch
from netpg_torchrl.distributed.comm import dropped_links
from netpg_torchrl.distributed.faults import RealisedGraph
from netpg_torchrl.distributed.setup import build_graph
from netpg_torchrl.functional.metrics import METRICS
from netpg_torchrl.graphs import complete_graph, graph_from_name
from netpg_torchrl.trainers import make_newsvendor_netpg

N, R, T = 3, 3, 3
BASE = DecentralisedConfig(n_agents=N, n_replications=R, n_iterations=T, peer_timeout=5.0)
EQUIV = [
    dataclasses.replace(BASE, policy=p, estimator=e)
    for p in ("coupled", "independent")
    for e in ("advantage", "td")
]
DROP = dataclasses.replace(
    BASE,
    topology="complete",
    link_drop=0.3,
    n_iterations=12,
    alpha0=0.02,
    seed=3,
    connectivity_window=4,
)
HEAVY_DROP = dataclasses.replace(
    BASE, topology="complete", link_drop=0.95, n_iterations=3, seed=1, connectivity_window=1
)
DROPIN = [
    dataclasses.replace(
        BASE, env=e, n_replications=2, n_iterations=2, estimator="q", gamma=0.8, num_cells=(16,)
    )
    for e in ("pettingzoo_newsvendor", "vmas:navigation")
]
CONFIGS = [*EQUIV, DROP, HEAVY_DROP, *DROPIN]


def _no_children():
    import multiprocessing

    assert multiprocessing.active_children() == []


def _resume_configs(root) -> list[DecentralisedConfig]:
    """Straight 4 iterations; 2 iterations with checkpoints; then --resume to 4."""
    base = dataclasses.replace(BASE, n_iterations=4, seed=5, estimator="td")
    part = dataclasses.replace(base, n_iterations=2, checkpoint_dir=str(root / "ckpt"))
    return [base, part, dataclasses.replace(part, n_iterations=4, resume=True)]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    extra = _resume_configs(tmp_path_factory.mktemp("dist"))
    results = launch([*CONFIGS, *extra], timeout=300, instrument=True)
    _no_children()
    assert results[0].errors == {}, results[0].errors
    return dict(zip(range(len(CONFIGS) + len(extra)), results))


def _single_process(cfg: DecentralisedConfig):
    kw = {
        f.name: getattr(cfg, f.name)
        for f in dataclasses.fields(cfg)
        if f.name
        in (
            "n_agents n_replications estimator policy topology period weights gamma alpha0 beta "
            "init_std belief_init seed demand opportunity_cost inventory_cost initial_inventory "
            "unbiased_scale"
        ).split()
    }
    return make_newsvendor_netpg(**kw).train(cfg.n_iterations)


@pytest.mark.parametrize("k", range(len(EQUIV)), ids=[f"{c.policy}-{c.estimator}" for c in EQUIV])
def test_same_metrics_as_single_process_trainer(runs, k):
    """Bit-identical on CPU: every metric of every iteration and run equals NetPGTrainer's."""
    ref = _single_process(EQUIV[k])
    got = runs[k].metrics
    assert got.batch_size == ref.batch_size == torch.Size([T, R])
    for name in METRICS:
        assert torch.equal(got[name], ref[name]), (name, got[name], ref[name])
    if EQUIV[k].policy == "coupled":  # the metric is live, not a constant that matches trivially
        assert bool((got["belief_error"] > 0).all())


def test_final_rows_are_the_single_process_copies(runs):
    """Agent i's row after T iterations is row i of the single-process copies ``[R, N, N]``."""
    cfg = EQUIV[0]
    kw = dict(n_agents=N, n_replications=R, estimator=cfg.estimator, policy=cfg.policy)
    trainer = make_newsvendor_netpg(**kw)
    trainer.train(T)
    for i in range(N):
        row = runs[0].results[i + 1]["row"]
        assert torch.equal(row["theta"], trainer.copies["theta"].data[:, i])


def test_communication_metrics(runs):
    """Per agent and iteration: one belief message per realised neighbour, bytes to match."""
    cfg, res = EQUIV[0], runs[0]
    g = graph_from_name(cfg.topology, N, period=cfg.period)
    row_bytes = R * N * N * 2 * 4 + 32  # one [R, N_o, K, 2] float32 row + the header
    for t in range(T):
        deg = g.adjacency(t).sum(-1)
        assert torch.equal(res.comm["consensus_messages"][t], deg)
        assert torch.equal(res.comm["consensus_bytes"][t], deg * row_bytes)
        assert bool((res.comm["diagnostic_messages"][t] == N - 1).all())
        assert bool((res.comm["env_messages"][t] > 0).all())
    assert int(res.comm["dropped_links"].sum()) == 0
    ind = runs[2].comm
    assert int(ind["consensus_messages"].sum()) == 0 and int(ind["diagnostic_bytes"].sum()) == 0


def _contains(payload: torch.Tensor, thetas: torch.Tensor) -> bool:
    """Whether a row of ``thetas`` ``[M, P]`` appears as a contiguous block of ``payload``."""
    if not payload.is_floating_point() or payload.numel() < thetas.shape[1]:
        return False
    windows = payload.reshape(-1).to(thetas.dtype).unfold(0, thetas.shape[1], 1)  # [W, P]
    return bool((windows[:, None, :] == thetas[None]).all(-1).any())


@pytest.mark.parametrize("k", [0, 1, 4])
def test_messages_follow_the_graph_and_hide_true_parameters(runs, k):
    """Agent i hears at step t only from its in-neighbours of the realised G_t (all of them);
    no rank receives another agent's theta_j except inside a belief row of the exchange."""
    cfg, res = CONFIGS[k], runs[k]
    real = RealisedGraph(build_graph(cfg), link_drop=cfg.link_drop, seed=cfg.seed)
    adj = [real.adjacency(t)[1] for t in range(cfg.n_iterations)]
    # every theta_j a rank other than j could have seen: before and after each step, per run
    flat = {
        i: torch.cat([th.reshape(th.shape[0], -1) for th in res.results[i + 1]["theta_log"]])
        for i in range(N)
    }
    others = {
        rank: torch.cat([flat[j] for j in range(N) if j != rank - 1]) for rank in range(N + 1)
    }
    for rank, out in res.results.items():
        for e in out["log"]:
            if e.channel == "consensus":
                assert rank > 0 and e.kind == "belief"
                assert bool(adj[e.step][rank - 1, e.src - 1]), (e.step, e.src, rank)
                continue
            if rank > 0 and e.channel == "env":
                assert e.src == 0
            if e.channel == "diagnostic":  # holder -> owner: the holder's belief about the owner
                assert rank > 0 and e.src > 0
            for p in e.payload:
                assert not _contains(p, others[rank]), (rank, e.channel, e.kind)
        if rank > 0:
            got = {}
            for e in out["log"]:
                if e.channel == "consensus":
                    got.setdefault(e.step, set()).add(e.src - 1)
            for t in range(cfg.n_iterations):
                want = set(adj[t][rank - 1].nonzero().flatten().tolist())
                assert got.get(t, set()) == want


def test_link_drops_run_on_and_beliefs_still_converge(runs):
    """p = 0.3 on the complete graph: links are lost, every 4-step union stays connected (some
    single steps do not), and the belief error still falls."""
    res = runs[len(EQUIV)]
    assert res.errors == {}
    assert int(res.comm["dropped_links"].sum()) > 0
    err = res.metrics["belief_error"].mean(-1)
    assert float(err[-1]) < 0.5 * float(err[0]), err
    assert res.disconnected_windows == []


def test_heavy_link_drops_report_disconnected_windows(runs):
    res = runs[len(EQUIV) + 1]
    assert res.errors == {}
    assert len(res.disconnected_windows) > 0
    a, b, k = res.disconnected_windows[0]
    assert b - a + 1 == 1 and k > 1


def test_realised_graph_warns_naming_the_window():
    real = RealisedGraph(complete_graph(4), link_drop=0.99, seed=0, window=2)
    with pytest.warns(RuntimeWarning, match=r"over steps 0\.\.1 has \d connected components"):
        for t in range(3):
            real.observe(t)
    assert real.disconnected[0][:2] == (0, 1)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        RealisedGraph(complete_graph(4), link_drop=0.0, seed=0, window=1).observe(0)


def test_dropped_links_are_symmetric_and_shared():
    a = dropped_links(5, 0.5, seed=2, step=7)
    assert torch.equal(a, a.mT) and not bool(a.diagonal().any())
    assert torch.equal(a, dropped_links(5, 0.5, seed=2, step=7))
    assert not bool(dropped_links(5, 0.0, seed=2, step=7).any())


@pytest.mark.parametrize("mode", ["die", "hang"])
def test_dead_or_hung_peer_stops_every_rank_with_its_name(mode):
    """Agent 1 (rank 2) dies / hangs at step 1: every other rank exits with an error naming
    rank 2 and step 1, within the bound; nothing is left running."""
    timeout = 2.0
    cfg = dataclasses.replace(BASE, n_iterations=4, peer_timeout=timeout, fault=(2, 1, mode))
    res = launch(cfg, timeout=120)
    _no_children()
    assert set(res.errors) == {0, 1, 2, 3}, res.errors
    for rank in (0, 1, 3):
        msg = res.errors[rank]
        assert "PeerFailure" in msg and "agent 1 (rank 2)" in msg and "step 1" in msg, msg
    # the failure bound (4 peer timeouts) after the slowest healthy rank's step-1 start
    others = [res.exit_times[r] for r in (0, 1, 3)]
    assert max(others) - min(others) < 4 * timeout + 2.0
    if mode == "hang":
        assert "killed by the launcher" in res.errors[2]


def test_resume_continues_bit_identically(runs):
    """Checkpoint after 2 iterations, restart every rank with resume=True: the 4-iteration
    history and every agent's row equal those of the uninterrupted run."""
    k = len(CONFIGS)
    straight, part, resumed = runs[k], runs[k + 1], runs[k + 2]
    assert part.metrics.batch_size[0] == 2 and resumed.metrics.batch_size[0] == 4
    for name in METRICS:
        assert torch.equal(resumed.metrics[name], straight.metrics[name]), name
    for i in range(N):
        a, b = resumed.results[i + 1]["row"], straight.results[i + 1]["row"]
        assert torch.equal(a["theta"], b["theta"])


@pytest.mark.parametrize("k", range(len(DROPIN)), ids=[c.env for c in DROPIN])
def test_dropin_mlp_agents_run_decentralised(runs, k):
    """MLP heads (make_coupled_policy's architecture) on PettingZoo and VMAS, one agent per rank."""
    res = runs[len(EQUIV) + 2 + k]
    assert res.errors == {}
    m = res.metrics
    assert m.batch_size == torch.Size([2, 2])
    assert bool(torch.isfinite(m["grad_norm"]).all()) and bool((m["grad_norm"] > 0).all())
    assert bool((m["belief_error"] > 0).all())
    row = res.results[1]["row"]
    assert row.batch_size == torch.Size([2, N])  # agent 0 holds its row [R, N_owner] only
    assert int(res.comm["consensus_messages"].sum()) > 0


def test_config_cli_round_trip():
    cfg = DecentralisedConfig.from_args(
        ["--n-agents", "4", "--link-drop", "0.2", "--no-diagnostics", "--num-cells", "8", "8"]
    )
    assert cfg.n_agents == 4 and cfg.world_size == 5 and cfg.link_drop == 0.2
    assert cfg.diagnostics is False and cfg.num_cells == (8, 8)
    with pytest.raises(ValueError, match="link_drop"):
        DecentralisedConfig(link_drop=1.0)


def test_torchrun_entry_refuses_a_wrong_world_size(capsys, monkeypatch):
    from netpg_torchrl.distributed.__main__ import main

    monkeypatch.setitem(os.environ, "RANK", "0")
    monkeypatch.setitem(os.environ, "WORLD_SIZE", "3")
    assert main(["--n-agents", "3"]) == 2
    assert "WORLD_SIZE = n_agents + 1 = 4" in capsys.readouterr().err
