"""Run configs: parity with the builder, validation, CLI, files, saving."""

from __future__ import annotations

import dataclasses
import inspect
import json

import pytest
import yaml

from netpg_torchrl.runs.config import (
    BACKENDS,
    ExperimentConfig,
    NetPGConfig,
    RunConfig,
    build_parser,
    field_docs,
    load_config_file,
    parse_args,
)
from netpg_torchrl.runs.experiment import BUILDERS
from netpg_torchrl.trainers import make_newsvendor_netpg


def test_netpg_config_mirrors_the_builder_signature():
    params = inspect.signature(make_newsvendor_netpg).parameters
    fields = dataclasses.fields(NetPGConfig)
    assert [f.name for f in fields] == list(params)
    for f in fields:
        assert f.default == params[f.name].default, f.name
        assert params[f.name].kind is inspect.Parameter.KEYWORD_ONLY


def test_every_field_is_documented():
    for cls in (NetPGConfig, RunConfig):
        docs = field_docs(cls)
        missing = [f.name for f in dataclasses.fields(cls) if not docs.get(f.name)]
        assert not missing, f"{cls.__name__} fields without a docstring: {missing}"


def test_every_backend_has_a_builder():
    assert set(BACKENDS) == set(BUILDERS)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"n_agents": 1}, "n_agents"),
        ({"n_agents": 2.5}, "n_agents"),
        ({"n_replications": 0}, "n_replications"),
        ({"estimator": "gae"}, "estimator"),
        ({"policy": "shared"}, "policy"),
        ({"topology": "hexagon"}, "topology"),
        ({"topology": "erdos_renyi"}, "topology='erdos_renyi'"),
        ({"period": 0}, "period"),
        ({"weights": "uniform"}, "weights"),
        ({"gamma": 1.0}, "gamma"),
        ({"gamma": 0.0}, "gamma"),
        ({"gamma": float("nan")}, "gamma"),
        ({"alpha0": 0.0}, "alpha0"),
        ({"alpha0": -1}, "alpha0"),
        ({"beta": 0.4}, "beta"),
        ({"beta": 1.0}, "beta"),
        ({"init_std": -0.1}, "init_std"),
        ({"belief_init": "random"}, "belief_init"),
        ({"seed": -1}, "seed"),
        ({"seed": 1.5}, "seed"),
        ({"demand": 0.0}, "demand"),
        ({"opportunity_cost": -1.0}, "opportunity_cost"),
        ({"inventory_cost": float("inf")}, "inventory_cost"),
        ({"unbiased_scale": "yes"}, "unbiased_scale"),
    ],
)
def test_netpg_config_rejects(kwargs, match):
    with pytest.raises(ValueError, match=match):
        NetPGConfig(**kwargs)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"n_iterations": 0}, "n_iterations"),
        ({"logger": ["wandb", "mlflow"]}, "logger"),
        ({"logger": []}, "logger"),
        ({"logger": ["none", "csv"]}, "none"),
        ({"wandb_mode": "disabled"}, "wandb_mode"),
        ({"checkpoint_every": -1}, "checkpoint_every"),
        ({"backend": "jax"}, "backend"),
        ({"resume": 1}, "resume"),
        ({"wandb_project": ""}, "wandb_project"),
    ],
)
def test_run_config_rejects(kwargs, match):
    with pytest.raises(ValueError, match=match):
        RunConfig(**kwargs)


def test_numbers_are_normalised():
    c = NetPGConfig(alpha0=2, gamma=0.9)
    assert isinstance(c.alpha0, float) and isinstance(c.gamma, float)
    assert RunConfig(logger="csv").logger == ["csv"]


def test_help_lists_the_main_options():
    text = " ".join(build_parser(defaults={"n_replications": 7}).format_help().split())
    for flag in (
        "--estimator",
        "--policy",
        "--topology",
        "--replications",
        "--iterations",
        "--alpha0",
        "--beta",
        "--seed",
        "--output-dir",
        "--logger",
        "--wandb-mode",
        "--resume",
        "--config",
    ):
        assert flag in text, flag
    assert "(default: 7)" in text  # overridden defaults are shown
    assert "discount factor" in text  # help comes from the field docstrings


def test_cli_parsing_and_aliases():
    argv = "--estimator td --replications 3 --iterations 9 --logger csv --no-progress"
    cfg = parse_args([*argv.split(), "--alpha0", "0.5", "--policy", "independent"])
    assert cfg.netpg.estimator == "td" and cfg.netpg.n_replications == 3
    assert cfg.netpg.alpha0 == 0.5 and cfg.netpg.policy == "independent"
    assert cfg.run.n_iterations == 9 and cfg.run.logger == ["csv"] and cfg.run.progress is False


def test_cli_errors_name_the_field(capsys):
    with pytest.raises(SystemExit):
        parse_args(["--gamma", "1.5"])
    assert "gamma" in capsys.readouterr().err


@pytest.mark.parametrize("suffix", [".yaml", ".json"])
def test_file_then_cli_precedence(tmp_path, suffix):
    data = {
        "netpg": {"estimator": "q", "seed": 4, "n_replications": 3},
        "run": {"n_iterations": 11},
    }
    path = tmp_path / f"cfg{suffix}"
    path.write_text(json.dumps(data) if suffix == ".json" else yaml.safe_dump(data))
    cfg = parse_args(["--config", str(path), "--seed", "5"], defaults={"n_replications": 20})
    assert cfg.netpg.estimator == "q"  # from the file
    assert cfg.netpg.seed == 5  # the flag beats the file
    assert cfg.netpg.n_replications == 3  # the file beats the defaults
    assert cfg.run.n_iterations == 11


def test_flat_file_and_unknown_keys(tmp_path):
    path = tmp_path / "flat.yaml"
    path.write_text("estimator: td\nn_iterations: 7\n")
    assert load_config_file(path) == {"netpg": {"estimator": "td"}, "run": {"n_iterations": 7}}
    path.write_text("estimater: td\n")
    with pytest.raises(ValueError, match="unknown field 'estimater'"):
        load_config_file(path)
    path.write_text("netpg: {gama: 0.9}\n")
    with pytest.raises(ValueError, match="unknown field netpg.gama"):
        load_config_file(path)


def test_saved_config_round_trips(tmp_path):
    cfg = ExperimentConfig(NetPGConfig(estimator="q", seed=3), RunConfig(n_iterations=5))
    yml, js = cfg.save(tmp_path)
    for path in (yml, js):
        again = ExperimentConfig.from_dict(load_config_file(path))
        assert again.netpg == cfg.netpg
        assert again.run.n_iterations == 5
        assert again.exp_name == cfg.exp_name and again.output_dir == cfg.output_dir
    assert cfg.exp_name == "newsvendor_coupled_q_tv_star_s3"
    assert cfg.group_name == "newsvendor_coupled_q_tv_star"  # seeds of one config share a group


def test_resumable_backends_are_those_that_checkpoint():
    from netpg_torchrl.runs.backends import BACKEND_TYPES
    from netpg_torchrl.runs.config import RESUMABLE_BACKENDS

    assert set(RESUMABLE_BACKENDS) == {n for n, c in BACKEND_TYPES.items() if c.supports_checkpoint}


@pytest.mark.parametrize(
    "content, match",
    [
        (None, r"--config .*missing.yaml: no such file"),
        ("netpg: [1, 2\n", r"--config .*c.yaml: cannot parse"),
        ("- 1\n- 2\n", "must hold a mapping, got list"),
        ("estimater: td\n", "unknown field 'estimater'"),
        ("gamma: 2.0\n", "gamma=2.0 must lie in the open interval"),
        (b"\xff\xfe\x00", r"--config .*c.yaml: cannot read it"),
    ],
)
def test_config_file_errors_exit_2_with_one_line(tmp_path, capsys, content, match):
    import re

    path = tmp_path / ("missing.yaml" if content is None else "c.yaml")
    if isinstance(content, bytes):
        path.write_bytes(content)
    elif content is not None:
        path.write_text(content)
    with pytest.raises(SystemExit) as info:
        parse_args(["--config", str(path)])
    err = capsys.readouterr().err
    assert info.value.code == 2 and "Traceback" not in err
    (line,) = [line for line in err.splitlines() if ": error: " in line]
    assert re.search(match, line), err
    with pytest.raises(SystemExit):  # a directory is not a config file either
        parse_args(["--config", str(tmp_path)])
    assert "is a directory, not a file" in capsys.readouterr().err


def test_help_documents_overwrite_and_resume():
    text = " ".join(build_parser().format_help().split())
    assert "--overwrite" in text and "deleting them first" in text
    assert "continue from <output_dir>/checkpoint.pt with the config saved there" in text
    assert "_fused before _s<seed>" in text
