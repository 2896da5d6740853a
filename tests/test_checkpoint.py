"""Checkpoint/resume and determinism: interrupted runs continue bit-identically."""

from __future__ import annotations

import importlib.util
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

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
    spec = importlib.util.spec_from_file_location("newsvendor_netpg_example", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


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
