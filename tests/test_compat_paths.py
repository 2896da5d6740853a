"""Names and module paths of the 0.1 layout still import (with a DeprecationWarning) and are the new objects."""

import importlib

import pytest

MOVED_MODULES = {
    "netpg_torchrl.trainers.fused": "netpg_torchrl.fused.engine",
    "netpg_torchrl.trainers.fused_kernels": "netpg_torchrl.fused.kernels",
    "netpg_torchrl.trainers.config": "netpg_torchrl.runs.config",
    "netpg_torchrl.trainers.checkpoint": "netpg_torchrl.runs.checkpoint",
    "netpg_torchrl.trainers.guards": "netpg_torchrl.runs.guards",
    "netpg_torchrl.trainers.logging": "netpg_torchrl.runs.logging",
    "netpg_torchrl.trainers.run": "netpg_torchrl.runs.experiment",
    "netpg_torchrl.baselines.evaluation": "netpg_torchrl.evaluation.team_value",
    "netpg_torchrl.objectives.paper_score": "netpg_torchrl.functional.score",
    "netpg_torchrl.modules.mellowmax": "netpg_torchrl.functional.policy",
}


@pytest.mark.parametrize("old,new", sorted(MOVED_MODULES.items()))
def test_old_module_paths_forward_to_new(old, new):
    new_mod = importlib.import_module(new)
    import sys

    sys.modules.pop(old, None)
    with pytest.warns(DeprecationWarning, match=new):
        old_mod = importlib.import_module(old)
    assert new_mod.__all__, new
    for name in new_mod.__all__:
        assert getattr(old_mod, name) is getattr(new_mod, name), (old, name)


@pytest.mark.parametrize(
    "name",
    ["FusedNewsvendorNetPG", "NetPGConfig", "run_experiment", "FiniteGuard", "evaluate_runs"],
)
def test_old_trainers_names_warn_and_resolve(name):
    import netpg_torchrl.trainers as trainers

    with pytest.warns(DeprecationWarning, match=name):
        obj = getattr(trainers, name)
    assert obj.__name__ == name


def test_unknown_trainers_name_raises():
    import netpg_torchrl.trainers as trainers

    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        trainers.nope  # noqa: B018


def test_dropin_module_keeps_env_batching_names():
    from netpg_torchrl.envs import batching
    from netpg_torchrl.trainers import dropin

    assert dropin.ReshapeBatch is batching.ReshapeBatch
    assert dropin.make_batched_env is batching.make_batched_env
