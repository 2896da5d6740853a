"""The drop-in builder on TorchRL-wrapped envs (PettingZoo, VMAS, the finite game)."""

from __future__ import annotations

import warnings

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Composite, Unbounded
from torchrl.envs import PettingZooWrapper, SerialEnv, StepCounter, TransformedEnv, VmasEnv

from netpg_torchrl.collectors import TwoHorizonCollector, lanes_for
from netpg_torchrl.envs import (
    FiniteMarkovPotentialGame,
    NewsvendorParallelEnv,
    PettingZooBatchedEnv,
)
from netpg_torchrl.envs.batching import ReshapeBatch, make_batched_env
from netpg_torchrl.evaluation import evaluate_runs
from netpg_torchrl.modules import make_coupled_policy
from netpg_torchrl.objectives.learned_baseline import LearnedBaseline
from netpg_torchrl.trainers.dropin import choose_estimator, make_dropin_netpg


def _newsvendor_fn(*, n_envs: int, seed: int):
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="PettingZoo in TorchRL is tested")
        return PettingZooWrapper(NewsvendorParallelEnv(n_agents=3), seed=seed)


def _spread_fn(*, n_envs: int, seed: int):
    mpe2 = pytest.importorskip("mpe2")
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="PettingZoo in TorchRL is tested")
        return PettingZooWrapper(mpe2.simple_spread_v4.parallel_env(N=2, max_cycles=4), seed=seed)


def _finite_fn(*, batch_size, seed: int):
    return FiniteMarkovPotentialGame(n_agents=2, batch_size=batch_size, seed=seed)


def test_short_netpg_run_on_a_pettingzoo_env(capsys):
    trainer = make_dropin_netpg(
        _newsvendor_fn,
        n_replications=2,
        collector="sync",
        gamma=0.6,
        alpha0=0.05,
        policy_kwargs={"num_cells": (8,)},
        baseline_kwargs={"num_cells": (8,)},
    )
    printed = capsys.readouterr().out
    assert "estimator='learned_baseline'" in printed and "cannot be reset" in printed
    env = trainer.collector.env
    # batched="auto": PettingZoo games are stepped by one PettingZooBatchedEnv
    assert isinstance(env, PettingZooBatchedEnv)
    assert env.batch_size == (2, 1)
    assert trainer.policy.action_key == ("agent", "action")
    assert isinstance(trainer.baseline, LearnedBaseline)
    before = trainer.copies.detach().clone()
    history = trainer.train(3)
    assert history.batch_size == (3, 2)
    for key in ("reward", "return_estimate", "grad_norm", "belief_error"):
        assert torch.isfinite(history[key]).all(), key
    assert not (trainer.copies.detach() == before).all()
    assert (trainer.baseline.n_fits > 0).any()
    value = evaluate_runs(
        _newsvendor_fn, trainer.policy, n_replications=2, episodes_per_run=2, horizon=4, gamma=0.6
    )
    rand = evaluate_runs(
        _newsvendor_fn, None, n_replications=2, episodes_per_run=2, horizon=4, gamma=0.6
    )
    assert value.per_run.shape == rand.per_run.shape == (2,)
    assert value.pooled.n_episodes == 4
    trainer.collector.shutdown()


def test_pettingzoo_env_in_a_serial_env_on_request():
    trainer = make_dropin_netpg(
        _newsvendor_fn, n_replications=2, batched="serial", verbose=False, collector="sync",
        policy_kwargs={"num_cells": (8,)}, baseline_kwargs={"num_cells": (8,)},
    )  # fmt: skip
    env = trainer.collector.env
    assert isinstance(env, TransformedEnv) and isinstance(env.base_env, SerialEnv)
    assert env.batch_size == (2, 1)


def test_terminating_pettingzoo_env_is_reset_and_invalid_samples_flagged():
    # max_cycles=4: PettingZoo refuses to step a finished episode, so the collector
    # must reset it. It truncates (not terminates) at 4 steps and cannot be reset to a
    # state, so by default a sample whose T1 + T2 window reaches the limit is cut and
    # dropped; truncation="terminate" (the old, biased treatment) keeps the windows
    # cut short and only flags samples with no state at T1.
    env = make_batched_env(_spread_fn, (6, 1), seed=0)
    policy = make_coupled_policy(env, n_replications=6, num_cells=(8,))
    for mode in ("auto", "terminate"):
        collector = TwoHorizonCollector(
            env, policy, gamma=0.9, estimator="q", group="agent", generator=torch.Generator(),
            truncation=mode,
        )  # fmt: skip
        for _ in range(3):
            batch = collector.collect()
            if mode == "auto":
                assert torch.equal(batch["cut"], batch["T1"] + batch["T2"][:, 0] >= 4)
                assert torch.equal(batch["valid"], ~batch["cut"])
            else:
                assert torch.equal(batch["valid"], batch["T1"] < 4)
            assert int(batch["env_steps"].max()) <= 4  # stops once every lane is done
    env.close()


def test_estimator_choice_for_restorable_and_plain_envs(capsys):
    finite = _finite_fn(batch_size=(2, 1), seed=0)
    assert choose_estimator(finite)[0] == "advantage"
    trainer = make_dropin_netpg(
        _finite_fn, n_replications=2, gamma=0.6, collector="sync", policy_kwargs={"num_cells": (4,)}
    )
    assert trainer.estimator == "advantage" and trainer.collector.env.batch_size == (2, 2)
    assert "can be reset to a saved state" in capsys.readouterr().out
    trainer.train(2)
    td = make_dropin_netpg(
        _finite_fn, n_replications=2, estimator="td", collector="sync", verbose=False
    )
    assert td.collector.env.batch_size == (2, 3)
    with pytest.raises(ValueError, match="cannot be reset to one"):
        make_dropin_netpg(_newsvendor_fn, n_replications=1, estimator="advantage")
    with pytest.raises(ValueError, match="not one of"):
        make_dropin_netpg(_newsvendor_fn, n_replications=1, estimator="gae")


def test_flat_vmas_batch_is_reshaped_and_partial_resets_pass_through():
    def vmas_fn(*, n_envs, seed):
        return VmasEnv("navigation", num_envs=n_envs, n_agents=2, max_steps=3, seed=seed)

    env = make_batched_env(vmas_fn, (2, 3, 1), seed=0)
    assert isinstance(env.transform, ReshapeBatch) and env.batch_size == (2, 3, 1)
    td = env.reset()
    td = env.rand_step(td)
    td.set("_reset", torch.tensor([True, False]).view(2, 1, 1, 1).expand(2, 3, 1, 1).clone())
    out = env.reset(td)  # a partial reset of run 0, through the reshape
    assert out.batch_size == (2, 3, 1)
    trainer = make_dropin_netpg(
        vmas_fn,
        n_replications=2,
        samples_per_run=3,
        verbose=False,
        policy_kwargs={"num_cells": (8,)},
        baseline_kwargs={"num_cells": (8,)},
    )
    m = trainer.train(2)
    assert m.batch_size == (2, 2) and torch.isfinite(m["reward"]).all()


@pytest.mark.parametrize("collector", ["sync", "queue"])
def test_a_step_counter_inside_a_vmas_factory_is_extended(collector):
    """The factory's own ``TransformedEnv`` stays whole under the reshape, so its
    StepCounter sees the flat batch it was built on and ``"extend"`` can lift it."""

    def vmas_fn(*, n_envs, seed):
        base = VmasEnv("navigation", num_envs=n_envs, n_agents=2, max_steps=None, seed=seed)
        return TransformedEnv(base, StepCounter(max_steps=2))

    kw = {"lanes_per_run": 2} if collector == "queue" else {}
    trainer = make_dropin_netpg(
        vmas_fn,
        n_replications=2,
        samples_per_run=4,
        collector=collector,
        gamma=0.9,
        verbose=False,
        policy_kwargs={"num_cells": (8,)},
        baseline_kwargs={"num_cells": (8,)},
        **kw,
    )
    col = trainer.collector
    (counter,) = col.truncation_plan.counters  # "auto" extends every StepCounter it finds
    batch = col.collect()
    assert counter.max_steps == 2  # restored after the rollout
    used = batch["ready"] if "ready" in batch.keys() else torch.ones_like(batch["valid"])
    assert used.any() and batch["valid"][used].all() and not batch["cut"].any()
    # the rollouts ran past the limit (gamma = 0.9: T1 + T2 > 2 for most samples)
    assert int(batch["T1"].max()) + int(batch["T2"].max()) > 2
    m = trainer.train(1)
    assert torch.isfinite(m["reward"]).all()


class _RootRewardGame(FiniteMarkovPotentialGame):
    """The finite game with its (identical) reward at the root, ``[*B, 1]``."""

    def _make_spec(self):
        super()._make_spec()
        self.reward_spec = Composite(
            reward=Unbounded(shape=(*self.batch_size, 1)), shape=self.batch_size
        )

    def _step(self, tensordict):
        out = super()._step(tensordict)
        r = out.pop(("agents", "reward"))
        out.set("reward", r[..., 0, :])
        return out


def test_a_root_reward_is_shared_by_all_agents():
    env = _RootRewardGame(n_agents=3, batch_size=(4, 1), seed=0)
    ref = FiniteMarkovPotentialGame(n_agents=3, batch_size=(4, 1), seed=0)
    qs = []
    for e, key in ((env, "reward"), (ref, None)):
        policy = make_coupled_policy(
            e, n_replications=4, num_cells=(8,), init_generator=torch.Generator()
        )
        policy.generator = torch.Generator().manual_seed(1)
        c = TwoHorizonCollector(
            e, policy, gamma=0.6, estimator="q", generator=torch.Generator(), reward_key=key
        )
        qs.append(c.collect()["agents", "q_value"])
    assert qs[0].shape == (4, 3, 1)
    assert torch.equal(qs[0], qs[1])


def test_unknown_batch_shapes_are_rejected():
    def odd_fn(*, n_envs, seed):
        return FiniteMarkovPotentialGame(n_agents=2, batch_size=(n_envs + 1,))

    with pytest.raises(ValueError, match="batch_size"):
        make_batched_env(odd_fn, (2, 1))
    td = TensorDict({}, batch_size=[])
    assert td.batch_size == ()


# ------------------------------------- the learned baseline: module, loss term, trainer
def _nv_fn(batch_size, seed):
    from netpg_torchrl.envs import NewsvendorEnv

    return NewsvendorEnv(n_agents=3, batch_size=batch_size, seed=seed)


def _lb_trainer(**kw):
    kw = {"n_replications": 2, "estimator": "learned_baseline", "collector": "sync", "seed": 1,
          "verbose": False, **kw}  # fmt: skip
    return make_dropin_netpg(_nv_fn, **kw)


def test_learned_baseline_is_a_trainer_module_not_a_postproc():
    from netpg_torchrl.objectives.learned_baseline import LearnedBaselineLoss

    trainer = _lb_trainer()
    assert trainer.collector.postproc is None
    assert isinstance(trainer.baseline_loss, LearnedBaselineLoss)
    assert trainer.baseline is trainer.baseline_loss.baseline
    assert isinstance(trainer.baseline_optimizer, torch.optim.Adam)
    # the warm-up batch fitted b (and stepped the trainer's optimizer) before any policy step
    assert trainer.iteration == 0 and trainer.baseline.n_fits.tolist() == [1, 1]
    trainer.step()
    state = trainer.state_dict()
    assert "postproc" not in state
    assert set(state["baseline"]) == {"module", "optimizer"}
    assert torch.equal(state["baseline"]["module"]["loc"], trainer.baseline.loc)
    assert state["baseline"]["optimizer"]["state"][0]["step"] == 2
    assert (
        make_dropin_netpg(_finite_fn, n_replications=2, verbose=False).state_dict()["baseline"]
        is None
    )


def test_policy_loss_sees_the_baseline_from_before_the_fit():
    trainer = _lb_trainer()
    seen = {}
    loss_forward = trainer.loss.forward

    def spy(td):
        bl = trainer.baseline
        seen["used"] = td["agents", "baseline"].clone()
        seen["now"] = bl.value(td[trainer.policy.observation_key]).detach().clone()
        seen["n_fits"] = bl.n_fits.clone()
        return loss_forward(td)

    trainer.loss.forward = spy
    before = trainer.baseline.n_fits.clone()
    trainer.step()
    # the loss ran before this batch's fit, with the value the baseline had then
    assert torch.equal(seen["n_fits"], before)
    assert torch.equal(seen["used"], seen["now"])
    assert (trainer.baseline.n_fits == before + 1).all()  # ... and the fit came after


def test_a_learned_baseline_as_postproc_is_taken_over_with_a_warning():
    # the 0.1 recipe: TwoHorizonCollector(..., postproc=LearnedBaseline(...)) + NetPGTrainer
    from netpg_torchrl.objectives.learned_baseline import LearnedBaseline
    from netpg_torchrl.trainers.netpg import NetPGTrainer

    # the 0.1 recipe's NetPGTrainer below takes the paper's plain step alpha0 / t^beta
    reference = _lb_trainer(baseline_warmup=0, step_rule="plain", alpha0=0.1).train(3)
    parts = _lb_trainer(baseline_warmup=0)
    old = parts.baseline
    obs_dim = parts.collector.env.observation_spec[old.observation_key].shape[-1]
    baseline = LearnedBaseline(
        n_replications=2, n_agents=3, obs_dim=obs_dim, observation_key=old.observation_key
    )
    baseline.load_state_dict(old.state_dict())
    parts.collector.postproc = baseline
    with pytest.warns(FutureWarning, match="postproc is a LearnedBaseline.*baseline_loss="):
        trainer = NetPGTrainer(
            collector=parts.collector,
            loss=parts.loss,
            consensus=parts.consensus,
            alpha0=0.1,
            beta=0.5,
        )
    assert trainer.baseline is baseline
    got = trainer.train(3)
    for key in reference.keys():
        assert torch.equal(got[key], reference[key]), key


def test_trainer_state_and_trainer_must_agree_on_the_baseline():
    from netpg_torchrl.trainers.netpg import NetPGTrainer

    with_bl = _lb_trainer()
    without = make_dropin_netpg(_nv_fn, n_replications=2, estimator="q", seed=1, verbose=False)
    with pytest.raises(ValueError, match="disagree on the learned baseline: the state has one"):
        without.load_state_dict(with_bl.state_dict())
    with pytest.raises(ValueError, match="disagree on the learned baseline: the state has none"):
        with_bl.load_state_dict(without.state_dict())
    with pytest.raises(ValueError, match="baseline_optimizer= needs baseline_loss="):
        NetPGTrainer(
            collector=without.collector,
            loss=without.loss,
            alpha0=0.1,
            baseline_optimizer=torch.optim.SGD([torch.zeros(1, requires_grad=True)], lr=1.0),
        )


def test_t1_draws_truncation_and_device_reach_the_collector():
    kw = dict(n_replications=2, gamma=0.6, policy_kwargs={"num_cells": (4,)}, verbose=False)
    trainer = make_dropin_netpg(_finite_fn, estimator="advantage", t1_draws=3, **kw)
    assert trainer.collector.env.batch_size == (2, lanes_for("advantage", 3)) == (2, 4)
    batch = trainer.collector.collect()
    assert batch.batch_size == (2, 3)  # one sample per draw
    assert trainer.step()["env_steps"].shape == (2,)
    naive = make_dropin_netpg(_finite_fn, truncation="terminate", **kw)
    assert naive.collector.truncation == "terminate"
    with pytest.raises(ValueError, match="truncation"):
        make_dropin_netpg(_finite_fn, truncation="cut", **kw)
    with pytest.raises(ValueError, match="t1_draws"):
        make_dropin_netpg(_newsvendor_fn, estimator="learned_baseline", t1_draws=2, **kw)
    with pytest.raises(ValueError, match="device"):
        make_dropin_netpg(_finite_fn, device="tpu", **kw)
    # device="cpu" given explicitly is the default, bit for bit
    a = make_dropin_netpg(_finite_fn, **kw).train(2)
    b = make_dropin_netpg(_finite_fn, device="cpu", **kw).train(2)
    assert (a == b).all()


def test_defaults_are_the_job_queue_with_its_samples_and_lanes(capsys):
    from netpg_torchrl.collectors import JobQueueCollector
    from netpg_torchrl.trainers.dropin import DEFAULT_SAMPLES_PER_RUN

    kw = dict(n_replications=2, gamma=0.6, policy_kwargs={"num_cells": (4,)})
    trainer = make_dropin_netpg(_finite_fn, **kw)
    col = trainer.collector
    assert isinstance(col, JobQueueCollector) and trainer.asynchronous
    assert col.samples_per_run == DEFAULT_SAMPLES_PER_RUN == 64
    assert col.env.batch_size == (2, 16)  # lanes_per_run = M // 4
    out = capsys.readouterr().out
    assert "collector='queue', samples_per_run=64, lanes_per_run=16 (the builder's defaults" in out
    history = trainer.train(1)
    assert history.batch_size == (1, 2) and (trainer.run_iterations == 1).all()
    # an explicit M keeps the queue and its lanes rule, and is not reported as a default
    eight = make_dropin_netpg(_finite_fn, samples_per_run=8, **kw)
    assert eight.collector.samples_per_run == 8 and eight.collector.env.batch_size == (2, 2)
    assert "samples_per_run=8" not in capsys.readouterr().out
    # the queue cannot take t1_draws > 1: the default is then the synchronous collector, M = 1
    draws = make_dropin_netpg(_finite_fn, t1_draws=2, verbose=False, **kw)
    assert type(draws.collector) is TwoHorizonCollector
    assert draws.collector.env.batch_size == (2, lanes_for("advantage", 2))
    sync = make_dropin_netpg(_finite_fn, collector="sync", verbose=False, **kw)
    assert type(sync.collector) is TwoHorizonCollector and sync.collector.env.batch_size == (2, 2)


def test_step_scale_eps_is_the_floor_of_the_normalised_scale():
    kw = dict(n_replications=2, gamma=0.6, collector="sync", samples_per_run=2, verbose=False)
    kw["policy_kwargs"] = {"num_cells": (4,)}
    floored = make_dropin_netpg(_finite_fn, step_scale_eps=1e3, **kw)
    assert floored.step_scale.eps == 1e3
    m = floored.train(2)
    assert torch.equal(m["step_scale"], torch.full_like(m["step_scale"], 1e3))
    free = make_dropin_netpg(_finite_fn, **kw).train(2)  # the default floor 1e-8 never binds
    assert (free["step_scale"] < 1e2).all()
