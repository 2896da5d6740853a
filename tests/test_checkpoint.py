"""Checkpoint/resume and determinism: interrupted runs continue bit-identically."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from _repo_scripts import load_script

from netpg_torchrl.runs.checkpoint import (
    CHECKPOINT_NAME,
    PREVIOUS_NAME,
    CheckpointError,
    check_compatible,
    load_checkpoint,
    save_checkpoint,
)
from netpg_torchrl.runs.config import ExperimentConfig, NetPGConfig, RunConfig
from netpg_torchrl.runs.experiment import run_experiment
from netpg_torchrl.trainers import make_newsvendor_netpg

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO / "examples" / "newsvendor_netpg.py"
SMALL = {"n_replications": 2, "seed": 3}


def _load_example():
    return load_script("examples/newsvendor_netpg.py", "newsvendor_netpg_example")


def _steps(trainer, n):
    return torch.stack([trainer.step() for _ in range(n)], 0)


def _assert_identical(a, b):
    assert a.keys() == b.keys()
    for k in a.keys():
        assert torch.equal(a[k], b[k]), k


@pytest.mark.parametrize(
    "kwargs", [{"estimator": "advantage"}, {"estimator": "td", "policy": "independent"}]
)
def test_resume_in_a_fresh_trainer_is_bit_identical(tmp_path, kwargs):
    reference = make_newsvendor_netpg(**SMALL, **kwargs)
    full = _steps(reference, 4)

    first = make_newsvendor_netpg(**SMALL, **kwargs)
    head = _steps(first, 2)
    path = save_checkpoint(
        tmp_path / CHECKPOINT_NAME, trainer_state=first.state_dict(), metrics=head, config={}
    )
    del first
    second = make_newsvendor_netpg(**SMALL, **kwargs)  # a new object, fresh RNGs
    data = load_checkpoint(path)
    second.load_state_dict(data["trainer"])
    assert second.iteration == 2
    tail = _steps(second, 2)
    _assert_identical(torch.cat([head, tail], 0), full)
    # the copies (parameters and beliefs) and the step size end up identical too
    assert torch.equal(reference.copies["theta"], second.copies["theta"])
    assert reference.optimizer.param_groups[0]["lr"] == second.optimizer.param_groups[0]["lr"]


def test_resume_restores_a_learned_baseline(tmp_path):
    """A stateful collector postproc (drop-in's learned baseline + Adam) is checkpointed too."""
    from netpg_torchrl.envs import NewsvendorEnv
    from netpg_torchrl.trainers.dropin import make_dropin_netpg

    def make():
        return make_dropin_netpg(
            lambda batch_size, seed: NewsvendorEnv(n_agents=3, batch_size=batch_size, seed=seed),
            n_replications=2,
            estimator="learned_baseline",
            collector="sync",
            seed=1,
            verbose=False,
        )

    full = _steps(make(), 4)
    first = make()
    head = _steps(first, 2)
    path = save_checkpoint(
        tmp_path / CHECKPOINT_NAME, trainer_state=first.state_dict(), metrics=None, config={}
    )
    second = make()
    second.load_state_dict(load_checkpoint(path)["trainer"])
    _assert_identical(torch.cat([head, _steps(second, 2)], 0), full)


class _RandomStartGame:
    """A finite game whose reset draws each reset lane's start state from the env's ``rng``,
    one draw per *reset* lane: a partial reset consumes fewer draws than a full one."""

    @staticmethod
    def make(**kw):
        from netpg_torchrl.envs.finite_game import FiniteMarkovPotentialGame

        class Game(FiniteMarkovPotentialGame):
            def _reset(self, tensordict=None, set_state=False, **kwargs):
                out = super()._reset(tensordict, set_state=set_state, **kwargs)
                if set_state:
                    return out
                mask = torch.ones(self.batch_size, dtype=torch.bool)
                if tensordict is not None and "_reset" in tensordict.keys():
                    mask = tensordict.get("_reset").reshape(self.batch_size)
                state = out.get("state").clone()
                u = torch.randint(0, self.n_states, (int(mask.sum()),), generator=self.rng)
                state[mask] = u
                return self._obs(state).update(out.exclude(*self._obs(state).keys()))

        return Game(**kw)


@pytest.mark.parametrize("estimator", ["advantage", "learned_baseline"])
def test_job_queue_resume_between_train_calls_is_bit_identical(tmp_path, estimator):
    """The drop-in default collector (the job queue; here more lanes than main jobs, so some
    lanes are not reset when an iteration begins): a break between
    ``train`` calls continues bit-identically, on an env whose resets draw random numbers
    per reset lane (so a queue that kept its lanes would consume other draws than one
    restarted by the load)."""
    from netpg_torchrl.collectors import JobQueueCollector
    from netpg_torchrl.trainers.dropin import make_dropin_netpg

    def make():
        return make_dropin_netpg(
            lambda batch_size, seed: _RandomStartGame.make(
                n_agents=3, n_states=3, n_actions=2, batch_size=batch_size, seed=seed
            ),
            n_replications=3, collector="queue", samples_per_run=2, lanes_per_run=4,
            estimator=estimator, seed=2,
            verbose=False,
        )  # fmt: skip

    ref = make()
    assert isinstance(ref.collector, JobQueueCollector)
    full = torch.cat([ref.train(2), ref.train(2)], 0)
    first = make()
    head = first.train(2)
    path = save_checkpoint(
        tmp_path / CHECKPOINT_NAME, trainer_state=first.state_dict(), metrics=None, config={}
    )
    second = make()
    second.load_state_dict(load_checkpoint(path)["trainer"])
    _assert_identical(torch.cat([head, second.train(2)], 0), full)


def test_same_seed_is_bit_identical_and_seeds_differ():
    a = _steps(make_newsvendor_netpg(**SMALL), 3)
    b = _steps(make_newsvendor_netpg(**SMALL), 3)
    _assert_identical(a, b)
    c = _steps(make_newsvendor_netpg(n_replications=2, seed=4), 1)
    assert not torch.equal(a["reward"][0], c["reward"][0])


def test_replications_draw_independent_streams():
    trainer = make_newsvendor_netpg(n_replications=4, seed=0)
    t1 = torch.stack([trainer.collector.collect()["T1"] for _ in range(4)], 0)  # [4, R]
    for r in range(4):
        for s in range(r + 1, 4):
            assert not torch.equal(t1[:, r], t1[:, s]), (r, s)
    theta = trainer.copies["theta"]
    assert not torch.equal(theta[0], theta[1])  # initial parameters differ too


def test_save_is_atomic_and_keeps_the_previous(tmp_path):
    trainer = make_newsvendor_netpg(**SMALL)
    path = tmp_path / CHECKPOINT_NAME
    save_checkpoint(path, trainer_state=trainer.state_dict(), metrics=None, config={})
    trainer.step()
    save_checkpoint(path, trainer_state=trainer.state_dict(), metrics=None, config={})
    assert load_checkpoint(path)["trainer"]["iteration"] == 1
    assert load_checkpoint(tmp_path / PREVIOUS_NAME)["trainer"]["iteration"] == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([CHECKPOINT_NAME, PREVIOUS_NAME])


def test_corrupt_checkpoint_is_refused(tmp_path):
    trainer = make_newsvendor_netpg(**SMALL)
    path = tmp_path / CHECKPOINT_NAME
    for _ in range(2):
        save_checkpoint(path, trainer_state=trainer.state_dict(), metrics=None, config={})
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="corrupt or truncated.*checkpoint.prev.pt"):
        load_checkpoint(path)
    path.write_bytes(b"")
    with pytest.raises(CheckpointError, match="corrupt or truncated"):
        load_checkpoint(path)
    with pytest.raises(CheckpointError, match="no checkpoint"):
        load_checkpoint(tmp_path / "nothing.pt")


@pytest.mark.parametrize(
    "change, match",
    [
        ({"n_agents": 3}, "n_agents=5 in the checkpoint, 3 now"),
        ({"estimator": "q"}, "estimator='advantage' in the checkpoint, 'q' now"),
        ({"seed": 1}, "seed"),
    ],
)
def test_incompatible_config_is_refused(change, match):
    saved = ExperimentConfig(NetPGConfig()).to_dict()
    now = ExperimentConfig(NetPGConfig(**change), RunConfig(n_iterations=5)).to_dict()
    with pytest.raises(CheckpointError, match=match):
        check_compatible(saved, now)
    check_compatible(saved, ExperimentConfig(NetPGConfig(), RunConfig(n_iterations=7)).to_dict())


def test_trainer_refuses_state_of_another_shape():
    state = make_newsvendor_netpg(n_agents=3, n_replications=2).state_dict()
    with pytest.raises(ValueError, match=r"copies\['theta'\] has shape"):
        make_newsvendor_netpg(n_agents=4, n_replications=2).load_state_dict(state)


def _cfg(tmp_path, n, **run):
    return ExperimentConfig(
        NetPGConfig(**SMALL),
        RunConfig(
            n_iterations=n,
            output_dir=str(tmp_path),
            logger=["none"],
            progress=False,
            checkpoint_every=2,
            plot=False,
            **run,
        ),
    )


def test_run_experiment_resume_matches_an_uninterrupted_run(tmp_path):
    full = run_experiment(_cfg(tmp_path / "full", 4), log=None).metrics
    part = run_experiment(_cfg(tmp_path / "part", 2), log=None)
    assert part.metrics.shape[0] == 2
    resumed = run_experiment(_cfg(tmp_path / "part", 4, resume=True), log=None)
    assert resumed.resumed_from == 2
    _assert_identical(resumed.metrics, full)
    saved = torch.load(tmp_path / "part" / "metrics.pt", weights_only=True)
    assert torch.equal(saved["reward"], full["reward"])
    other = ExperimentConfig(
        NetPGConfig(n_replications=2, seed=3, estimator="q"), _cfg(tmp_path, 5).run
    )
    other.run.output_dir, other.run.resume = str(tmp_path / "part"), True
    with pytest.raises(CheckpointError, match="different configuration"):
        run_experiment(other, log=None)


def test_run_experiment_resume_of_a_job_queue_run_is_bit_identical(tmp_path):
    """The run layer advances a queue run by ``trainer.train(1)``: no job in flight at a
    checkpoint, and each train() restarts the queue, so the resumed run matches."""

    def cfg(path, n, **run):
        c = _cfg(path, n, **run)
        c.netpg = NetPGConfig(**SMALL, collector="queue", lanes_per_run=2)  # backend torchrl
        return c

    full = run_experiment(cfg(tmp_path / "full", 4), log=None).metrics
    run_experiment(cfg(tmp_path / "part", 2), log=None)
    resumed = run_experiment(cfg(tmp_path / "part", 4, resume=True), log=None)
    assert resumed.resumed_from == 2
    _assert_identical(resumed.metrics, full)


def test_sigterm_saves_and_resume_continues(tmp_path):
    """The example stops cleanly on SIGTERM; --resume then reproduces an uninterrupted run."""
    out = tmp_path / "run"
    env = {**os.environ, "WANDB_MODE": "offline", "WANDB_SILENT": "true"}
    base = [sys.executable, str(EXAMPLE)]
    args = [
        *("--replications", "2", "--seed", "3", "--logger", "csv", "--no-progress"),
        *("--checkpoint-every", "1", "--no-plot", "--output-dir", str(out)),
    ]
    proc = subprocess.Popen(
        [*base, *args, "--iterations", "400"],
        env=env,
        cwd=tmp_path,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.monotonic() + 60
    while not (out / CHECKPOINT_NAME).exists():
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
        time.sleep(0.02)
    proc.send_signal(signal.SIGTERM)
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 128 + signal.SIGTERM, stderr
    assert "Traceback" not in stderr
    assert "interrupted by SIGTERM" in stdout
    k = load_checkpoint(out / CHECKPOINT_NAME)["trainer"]["iteration"]
    assert 1 <= k < 400
    n = k + 2
    # Resume in this process through the example's main(): the checkpoint crosses processes.
    assert _load_example().main([*args, "--iterations", str(n), "--resume"]) == 0
    got = torch.load(out / "metrics.pt", weights_only=True)
    ref = _steps(make_newsvendor_netpg(**SMALL), n)
    for key in ref.keys():
        assert torch.equal(got[key], ref[key]), key


# Non-default flags: resuming must restore every one of them from the checkpoint.
FLAGS = [
    *("--replications", "2", "--seed", "3", "--estimator", "td", "--alpha0", "0.5"),
    *("--logger", "csv", "--no-progress", "--no-plot", "--checkpoint-every", "1"),
]
FLAGS_AS_KWARGS = {"n_replications": 2, "seed": 3, "estimator": "td", "alpha0": 0.5}


def _interrupt_at_step(monkeypatch, k: int, sig=signal.SIGINT):
    """Make the torchrl trainer deliver ``sig`` to this process during its ``k``-th step (a Ctrl-C)."""
    from netpg_torchrl.runs import backends

    real = backends.BUILDERS["torchrl"]

    def builder(cfg):
        trainer = real(cfg)
        step, calls = trainer.step, [0]

        def interrupted_step():
            calls[0] += 1
            if calls[0] == k:
                os.kill(os.getpid(), sig)
            return step()

        trainer.step = interrupted_step
        return trainer

    monkeypatch.setitem(backends.BUILDERS, "torchrl", builder)


def test_the_printed_resume_advice_works_as_printed(tmp_path, monkeypatch, capsys):
    """Ctrl-C after iteration 2 of 5, then exactly the advice printed: the saved config is restored."""
    import shlex

    out = tmp_path / "run"
    example = _load_example()
    with monkeypatch.context() as m:
        _interrupt_at_step(m, 2)
        code = example.main([*FLAGS, "--iterations", "5", "--output-dir", str(out)])
    assert code == 128 + signal.SIGINT
    printed = capsys.readouterr().out
    advice = next(line for line in printed.splitlines() if "Continue with" in line)
    args = shlex.split(advice.split("Continue with", 1)[1])
    assert args == ["--resume", "--output-dir", str(out)]
    assert example.main(args) == 0  # only --resume --output-dir: 2 replications, td, alpha0 0.5
    got = torch.load(out / "metrics.pt", weights_only=True)
    ref = _steps(make_newsvendor_netpg(**FLAGS_AS_KWARGS), 5)  # continued up to the saved 5
    for key in ref.keys():
        assert torch.equal(got[key], ref[key]), key
    # the CSV logs hold each iteration once
    rows = (out / "csv").glob("*/scalars/reward/mean.csv")
    assert [r.split(",")[0] for r in next(rows).read_text().splitlines()] == list("12345")


def test_resume_refuses_flags_that_change_the_run(tmp_path, capsys):
    from netpg_torchrl.runs.config import parse_args, resume_config

    out = tmp_path / "run"
    run_experiment(_cfg(out, 2), log=None)
    cfg = parse_args(["--resume", "--output-dir", str(out)])
    assert cfg.netpg == NetPGConfig(**SMALL) and cfg.run.n_iterations == 2
    assert cfg.run.logger == ["none"] and cfg.run.checkpoint_every == 2  # restored too
    # safe to change: how far, and the reporting
    more = parse_args(
        ["--resume", "--output-dir", str(out), "--iterations", "9", "--logger", "csv"]
    )
    assert more.run.n_iterations == 9 and more.run.logger == ["csv"] and more.netpg == cfg.netpg
    # the same values as saved are fine, in any spelling
    parse_args(["--resume", "--output-dir", str(out), "--seed", "3", "--alpha0", "0.1"])
    with pytest.raises(SystemExit) as info:
        parse_args(["--resume", "--output-dir", str(out), "--seed", "9", "--backend", "fused"])
    err = capsys.readouterr().err
    assert info.value.code == 2 and "Traceback" not in err
    assert "--seed 9 (saved: 3)" in err and "--backend 'fused' (saved: 'torchrl')" in err
    with pytest.raises(ValueError, match=r"--estimator 'q' \(saved: 'advantage'\) differ"):
        resume_config(out, {"netpg": {"estimator": "q"}})


def test_resume_with_fewer_iterations_than_done_says_so(tmp_path):
    out = tmp_path / "run"
    run_experiment(_cfg(out, 4), log=None)
    saved = (out / "config.yaml").read_text()
    with pytest.raises(CheckpointError, match=r"went further: its checkpoint has done 4 .* N > 4"):
        run_experiment(_cfg(out, 3, resume=True), log=None)
    with pytest.raises(CheckpointError, match="is already complete"):
        run_experiment(_cfg(out, 4, resume=True), log=None)
    assert (out / "config.yaml").read_text() == saved  # nothing rewritten


@pytest.mark.parametrize(
    "setup, extra, match",
    [
        ("none", [], "no checkpoint at .*nothing to resume"),
        ("corrupt", [], "corrupt or truncated"),
        ("ok", ["--estimator", "q"], r"--estimator 'q' \(saved: 'advantage'\)"),
        ("old", [], "holds a config this version cannot use"),
        ("fused", ["--backend", "fused"], "backend='fused' .* nothing to resume"),
        ("fused", [], "used backend='fused', which keeps no checkpoint"),
    ],
)
def test_resume_errors_exit_2_with_one_line(tmp_path, capsys, setup, extra, match):
    out = tmp_path / "run"
    out.mkdir()
    if setup in ("ok", "corrupt", "old"):
        run_experiment(_cfg(out, 2), log=None)
    if setup == "corrupt":
        (out / CHECKPOINT_NAME).write_bytes(b"not a checkpoint")
    if setup == "old":
        data = load_checkpoint(out / CHECKPOINT_NAME)
        data["config"]["netpg"]["n_agent"] = 5  # a field this version does not know
        torch.save(data, out / CHECKPOINT_NAME)
    if setup == "fused":
        run_experiment(_cfg(out, 2, backend="fused"), log=None)
    try:
        code = _load_example().main(["--resume", "--output-dir", str(out), *extra])
    except SystemExit as exit_:  # errors found while parsing exit through argparse
        code = exit_.code
    err = capsys.readouterr().err
    assert code == 2 and "Traceback" not in err
    (line,) = [line for line in err.splitlines() if ": error: " in line]  # (after the usage)
    assert re.search(match, line), err


def test_sigint_on_the_fused_backend_keeps_the_metrics(tmp_path, monkeypatch):
    """Ctrl-C during the one engine.run call: clean stop, 130, and the first k iterations saved."""
    from netpg_torchrl.runs import backends

    real = backends.BUILDERS["fused"]

    def builder(cfg):
        engine = real(cfg)
        update, calls = engine._update, [0]

        def interrupted_update(idx, record):
            calls[0] += 1
            if calls[0] == 10:
                os.kill(os.getpid(), signal.SIGINT)
            return update(idx, record)

        engine._update = interrupted_update
        return engine

    monkeypatch.setitem(backends.BUILDERS, "fused", builder)
    res = run_experiment(_cfg(tmp_path, 30, backend="fused"), log=None)
    assert res.exit_code == 128 + signal.SIGINT
    k = res.metrics.shape[0]
    assert 1 <= k < 30 and "checkpoint" not in res.files
    assert "keeps no checkpoint to resume" in res.report()
    monkeypatch.setitem(backends.BUILDERS, "fused", real)
    ref = backends.build_backend(res.config).advance(30)  # the uninterrupted run
    for key in ref.keys():  # the saved iterations are exactly its first k
        assert torch.equal(res.metrics[key], ref[key][:k]), key
    saved = torch.load(tmp_path / "metrics.pt", weights_only=True)
    assert saved["reward"].shape[0] == k
