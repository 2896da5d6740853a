"""Bad inputs fail early, with the error type and a message that names what is wrong."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from netpg_torchrl.collectors import TwoHorizonCollector
from netpg_torchrl.envs import FiniteMarkovPotentialGame, NewsvendorEnv
from netpg_torchrl.envs.batching import make_batched_env
from netpg_torchrl.graphs import SequenceGraph, StaticGraph, graph_from_name, time_varying_star
from netpg_torchrl.modules import CoupledCategoricalHead, CoupledPolicy, InventoryLinearFeatures
from netpg_torchrl.modules.beliefs import make_belief_copies, paper_parameters
from netpg_torchrl.objectives import NetPGLoss
from netpg_torchrl.runs.checkpoint import CHECKPOINT_NAME, CheckpointError, save_checkpoint
from netpg_torchrl.runs.config import (
    ExperimentConfig,
    NetPGConfig,
    RunConfig,
    load_config_file,
)
from netpg_torchrl.runs.experiment import run_experiment
from netpg_torchrl.trainers import make_dropin_netpg, make_newsvendor_netpg
from netpg_torchrl.transforms import ConsensusTransform

R, N = 2, 3


class NoGroupEnv(EnvBase):
    """A TorchRL env with flat keys and no ``"agents"`` group."""

    def __init__(self):
        super().__init__(batch_size=torch.Size([R, 1]))
        self.observation_spec = Composite(observation=Unbounded(shape=(R, 1, 3)), shape=(R, 1))
        self.action_spec = Composite(action=Categorical(n=3, shape=(R, 1)), shape=(R, 1))
        self.reward_spec = Composite(reward=Unbounded(shape=(R, 1, 1)), shape=(R, 1))

    def _reset(self, tensordict=None, **kwargs):
        return TensorDict(
            {"observation": torch.zeros(R, 1, 3), "done": torch.zeros(R, 1, 1, dtype=torch.bool)},
            batch_size=self.batch_size,
        ).update({"terminated": torch.zeros(R, 1, 1, dtype=torch.bool)})

    def _step(self, tensordict):
        out = self._reset()
        out.set("reward", torch.zeros(R, 1, 1))
        return out

    def _set_seed(self, seed):
        self.rng = torch.Generator().manual_seed(seed or 0)


def _policy(n=N, rep=R):
    copies = make_belief_copies(
        paper_parameters(rep, n, generator=torch.Generator().manual_seed(0))
    )
    head = CoupledCategoricalHead(copies, features=InventoryLinearFeatures())
    return CoupledPolicy(head, observation_key=("agents", "inventory"))


def _collect_without_group():
    TwoHorizonCollector(NoGroupEnv(), _policy(), gamma=0.9, estimator="q").collect()


def _disconnected_sequence():
    adj = torch.zeros(4, N, N, dtype=torch.bool)
    adj[:, 0, 1] = adj[:, 1, 0] = True  # agent 2 never hears from anyone
    SequenceGraph(adj)


def _disconnected_static_graph():
    StaticGraph(torch.zeros(N, N, dtype=torch.bool))


def _beliefs_not_square():
    theta = torch.zeros(R, N, N - 1, N, 2)
    CoupledCategoricalHead(
        TensorDict({"theta": theta}, batch_size=[R, N, N - 1]), features=InventoryLinearFeatures()
    )


def _consensus_on_wrong_agent_count():
    copies = TensorDict({"theta": torch.zeros(R, N + 1, N + 1, 2)}, batch_size=[R, N + 1, N + 1])
    ConsensusTransform(time_varying_star(N)).mix_(copies)


def _trainer_state_of_other_shape():
    state = make_newsvendor_netpg(n_agents=N, n_replications=R).state_dict()
    make_newsvendor_netpg(n_agents=N + 1, n_replications=R).load_state_dict(state)


def _checkpoint_of_another_config(tmp_path):
    saved = ExperimentConfig(NetPGConfig(n_agents=N, n_replications=R))
    trainer = make_newsvendor_netpg(n_agents=N, n_replications=R)
    save_checkpoint(
        tmp_path / CHECKPOINT_NAME,
        trainer_state=trainer.state_dict(),
        metrics=None,
        config=saved.to_dict(),
    )
    now = ExperimentConfig(
        NetPGConfig(n_agents=N + 1, n_replications=R, estimator="td"),
        RunConfig(n_iterations=2, output_dir=str(tmp_path), logger=["none"], resume=True),
    )
    run_experiment(now, log=None)


def _truncated_checkpoint(tmp_path):
    path = tmp_path / CHECKPOINT_NAME
    save_checkpoint(path, trainer_state=_policy_state(), metrics=None, config={})
    path.write_bytes(path.read_bytes()[:100])
    cfg = ExperimentConfig(
        NetPGConfig(n_replications=R),
        RunConfig(n_iterations=2, output_dir=str(tmp_path), logger=["none"], resume=True),
    )
    run_experiment(cfg, log=None)


def _policy_state():
    return make_newsvendor_netpg(n_replications=R).state_dict()


def _trainer(**kw):
    return make_newsvendor_netpg(n_agents=N, n_replications=R, **kw)


def _finite_fn(*, batch_size, seed):
    return FiniteMarkovPotentialGame(n_agents=2, batch_size=batch_size, seed=seed)


def _dropin(env_fn=_finite_fn, **kw):
    return make_dropin_netpg(env_fn, n_replications=R, estimator="q", verbose=False, **kw)


def _env_fn_without_return(*, n_envs, seed):
    FiniteMarkovPotentialGame(n_agents=2, batch_size=[n_envs], seed=seed)  # forgot `return`


def _config_file_with_typo(tmp_path):
    (tmp_path / "c.yaml").write_text("netpg:\n  n_agent: 5\n")
    load_config_file(tmp_path / "c.yaml")


CASES = [
    # (id, thunk, error, match)
    ("unknown topology (config)", lambda: NetPGConfig(topology="hexagon"), ValueError, "topology='hexagon'"),
    ("unknown topology (builder)", lambda: make_newsvendor_netpg(topology="hexagon"), ValueError, "unknown graph name 'hexagon'"),
    ("unknown estimator (config)", lambda: NetPGConfig(estimator="gae"), ValueError, "estimator='gae'"),
    ("unknown estimator (builder)", lambda: make_newsvendor_netpg(estimator="gae"), ValueError, "estimator='gae'"),
    ("unknown policy", lambda: NetPGConfig(policy="shared"), ValueError, "policy='shared'"),
    ("gamma = 1", lambda: NetPGConfig(gamma=1.0), ValueError, r"gamma=1.0 must lie in the open interval \(0, 1\)"),
    ("gamma < 0 (builder)", lambda: make_newsvendor_netpg(gamma=-0.5), ValueError, "gamma=-0.5"),
    ("beta = 1", lambda: NetPGConfig(beta=1.0), ValueError, r"beta=1.0 must lie in \[1/2, 1\)"),
    ("beta < 1/2 (builder)", lambda: make_newsvendor_netpg(beta=0.25), ValueError, "beta=0.25"),
    ("alpha0 = 0", lambda: NetPGConfig(alpha0=0.0), ValueError, "alpha0=0.0 must be > 0"),
    ("alpha0 < 0 (builder)", lambda: make_newsvendor_netpg(alpha0=-1.0), ValueError, "alpha0=-1.0"),
    ("replications = 0", lambda: NetPGConfig(n_replications=0), ValueError, "n_replications=0 must be an int >= 1"),
    ("replications = 0 (builder)", lambda: make_newsvendor_netpg(n_replications=0), ValueError, "n_replications=0"),
    ("one agent", lambda: NetPGConfig(n_agents=1), ValueError, "n_agents=1 must be an int >= 2"),
    ("period = 0", lambda: NetPGConfig(period=0), ValueError, "period=0 must be an int >= 1"),
    ("graph never connects", _disconnected_sequence, ValueError, "Assumption 1.*steps 0..3 has 2 connected components"),
    ("disconnected static graph", _disconnected_static_graph, ValueError, "Assumption 1"),
    ("env without an agent group", _collect_without_group, KeyError, r"\('agents', 'inventory'\)"),
    ("beliefs not [R, N, N]", _beliefs_not_square, ValueError, r"\[\*replications, n_agents, n_agents\]"),
    ("copies for N+1 agents", _consensus_on_wrong_agent_count, ValueError, r"batch dims \[\*R, 3, 3\]"),
    ("trainer state of another shape", _trainer_state_of_other_shape, ValueError, r"copies\['theta'\] has shape"),
    ("unknown logger", lambda: RunConfig(logger=["mlflow"]), ValueError, "logger='mlflow'"),
    # library-level: envs, graphs, beliefs, loss, trainer, builders
    ("env batch_size=[-1]", lambda: NewsvendorEnv(batch_size=[-1]), ValueError, r"batch_size must be a sequence of positive ints.*got batch_size=\[-1\]"),
    ("env batch_size=0", lambda: NewsvendorEnv(batch_size=0), ValueError, "got batch_size=0"),
    ("env batch_size=[2.0]", lambda: NewsvendorEnv(batch_size=[2.0]), ValueError, r"got batch_size=\[2.0\]"),
    ("finite game batch_size=[-1]", lambda: FiniteMarkovPotentialGame(batch_size=[-1]), ValueError, r"got batch_size=\[-1\]"),
    ("loss on a Linear", lambda: NetPGLoss(torch.nn.Linear(2, 2), gamma=0.9), TypeError, r"NetPGLoss\(policy=Linear\) needs a policy with a method holder_log_prob_sum.*CoupledPolicy"),
    ("ring of one agent", lambda: graph_from_name("ring", 1), ValueError, "n=1: a communication graph needs n >= 2 agents"),
    ("std = -1", lambda: paper_parameters(R, N, std=-1), ValueError, r"std=-1 must be a standard deviation: a real number >= 0"),
    ("std = inf", lambda: paper_parameters(R, N, std=math.inf), ValueError, "std=inf must be finite"),
    ("paper_parameters(2.0, .)", lambda: paper_parameters(2.0, N), ValueError, "n_replications must be an int >= 1, got n_replications=2.0"),
    ("belief scale < 0", lambda: make_belief_copies(paper_parameters(R, N), scale=-0.3), ValueError, "scale=-0.3 must be a standard deviation"),
    ("train(2.5)", lambda: _trainer().train(2.5), ValueError, "n_iterations=2.5 must be an int .*got a float"),
    ("train('3')", lambda: _trainer().train("3"), ValueError, "n_iterations='3' must be an int .*got a str"),
    ("train(True)", lambda: _trainer().train(True), ValueError, "n_iterations=True must be an int"),
    ("train(callback=1)", lambda: _trainer().train(1, callback=1), TypeError, "callback=1 must be a callable"),
    ("builder alpha0='0.1'", lambda: _trainer(alpha0="0.1"), ValueError, r"alpha0='0.1' must be positive \(a finite real"),
    ("builder alpha0=inf", lambda: _trainer(alpha0=math.inf), ValueError, "alpha0=inf must be positive"),
    ("builder seed=-1", lambda: _trainer(seed=-1), ValueError, r"seed=-1 must lie in \[0, "),
    ("builder seed=1.5", lambda: _trainer(seed=1.5), ValueError, "seed=1.5 must be an int"),
    ("builder n_replications=2.0", lambda: make_newsvendor_netpg(n_replications=2.0), ValueError, "n_replications=2.0 must be an int >= 1"),
    ("builder init_std=-1", lambda: _trainer(init_std=-1.0), ValueError, "std=-1.0 must be a standard deviation"),
    ("dropin env_fn returns None", lambda: _dropin(_env_fn_without_return), TypeError, "env_fn _env_fn_without_return returned NoneType, not a TorchRL EnvBase.*missing `return`"),
    ("dropin env_fn without kwargs", lambda: _dropin(lambda: FiniteMarkovPotentialGame()), TypeError, r"env_fn <lambda>\(\) must accept the keyword arguments n_envs= \(or batch_size=\) and seed="),
    ("dropin env_fn without seed", lambda: _dropin(lambda n_envs: None), TypeError, r"<lambda>\(n_envs\) must accept .* seed="),
    ("dropin env_fn an env", lambda: _dropin(FiniteMarkovPotentialGame()), TypeError, "env_fn must be a callable .* not an env it built"),
    ("dropin batched='threads'", lambda: _dropin(batched="threads"), ValueError, r"batched='threads' must be one of \['serial', 'parallel', 'adapter', 'auto'\]"),
    ("dropin seed=-1", lambda: _dropin(seed=-1), ValueError, r"seed=-1 must lie in \[0, "),
    ("dropin n_replications=2.0", lambda: make_dropin_netpg(_finite_fn, n_replications=2.0), ValueError, "n_replications=2.0 must be an int"),
    ("dropin samples_per_run=0", lambda: _dropin(samples_per_run=0), ValueError, "samples_per_run=0 must be an int >= 1"),
    ("batched env batched='threads'", lambda: make_batched_env(_finite_fn, (2, 1), batched="threads"), ValueError, "batched='threads'"),
]  # fmt: skip
TMP_CASES = [
    ("checkpoint of another config", _checkpoint_of_another_config, CheckpointError, "different configuration: estimator='advantage'.*n_agents=3 in the checkpoint, 4 now"),
    ("truncated checkpoint", _truncated_checkpoint, CheckpointError, "corrupt or truncated"),
    ("config file typo", _config_file_with_typo, ValueError, r"unknown field netpg.n_agent"),
]  # fmt: skip


@pytest.mark.parametrize("thunk, error, match", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_input(thunk, error, match):
    with pytest.raises(error, match=match):
        thunk()


@pytest.mark.parametrize(
    "thunk, error, match", [c[1:] for c in TMP_CASES], ids=[c[0] for c in TMP_CASES]
)
def test_bad_input_on_disk(tmp_path, thunk, error, match):
    with pytest.raises(error, match=match):
        thunk(tmp_path)


@pytest.mark.parametrize("estimator", ["q", "advantage", "td"])
def test_a_valid_loss_prints(estimator, capsys):
    # repr/print of a valid loss used to raise AttributeError: ... 'in_keys'.
    loss = _trainer(estimator=estimator).loss
    print(loss)
    text = capsys.readouterr().out
    assert text.startswith("NetPGLoss(") and "policy=CoupledPolicy(" in text
    assert "out_keys=['loss_netpg', 'reward_estimate', 'return_estimate']" in text
    assert f"in_keys={loss.in_keys}" in " ".join(text.split())
    loss.set_keys(q_value=("agents", "q"))  # remapped keys print too
    assert "('agents', 'q')" in repr(loss) and str(loss) == repr(loss)
