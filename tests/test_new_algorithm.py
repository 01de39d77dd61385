"""Adding an algorithm is its declaration and its learner, nothing else: a throwaway algorithm
registered at run time (DDPG's learner with its own default exploration noise) trains, resumes,
shows its fields in `--help --algorithm`, has the other algorithms' fields refused and acts with
its own default, with no edit to the package. And no algorithm's name is written in the package
outside its own settings module."""

import ast
import dataclasses
import pathlib

import numpy as np
import pytest

import kdac_jax
from conftest import tiny
from kdac_jax import algorithms, checkpoint, cli
from kdac_jax import config as config_lib
from kdac_jax.algorithms import td3_settings
from kdac_jax.config import ConfigError
from kdac_jax.metrics_log import read_metrics
from kdac_jax.settings import AlgorithmSettings, setting

PACKAGE = pathlib.Path(kdac_jax.__file__).parent
NAME = "ddpg_loud"


@pytest.fixture
def loud_ddpg():
    """DDPG's learner under a test name, exploring with N(0, 0.3) where the config leaves it."""
    settings = algorithms.register(AlgorithmSettings(
        name=NAME, title="DDPG with louder exploration (a test's)",
        learner="kdac_jax.algorithms.td3:make_ddpg_learner", policy="kdac_jax.algorithms.td3:make_policy",
        defaults={"explore_noise": 0.3}))
    yield settings
    algorithms.unregister(NAME)


def small(**overrides) -> dict:
    """TINY less the fields it does not read, at a size that trains in seconds."""
    return tiny({"algorithm": NAME, "total_steps": 600, "actor_hidden": (16,), "critic_hidden": (16,),
                 "eval_every": 400, **overrides})


def test_a_registered_algorithm_trains_resumes_and_loads(loud_ddpg, tmp_path):
    run_dir = tmp_path / "loud"
    summary = kdac_jax.train(small(), run_dir=run_dir, progress=False)
    assert summary["finished"] and summary["env_steps"] == 600
    assert config_lib.load_yaml(run_dir / "config.yaml")["algorithm"] == NAME
    resumed = kdac_jax.train({"total_steps": 800}, run_dir=run_dir, resume=True, progress=False)
    assert resumed["finished"] and resumed["env_steps"] == 800 and checkpoint.latest_step(run_dir) == 800
    records = read_metrics(run_dir)
    assert [r["env_steps"] for r in records][-1] == 800 and all(np.isfinite(r["training/critic_loss"])
                                                                 for r in records if "training/critic_loss" in r)
    policy, config = kdac_jax.load_policy(run_dir)
    assert config.algorithm == NAME and config.acting_noise == 0.3
    assert np.all(np.abs(np.asarray(policy(np.zeros((2, 2), np.float32)))) <= 1.0)


def test_a_registered_algorithm_has_its_defaults_help_and_refusals(loud_ddpg):
    config = config_lib.make_config(small())
    assert (config.acting_actor, config.acting_noise) == ("online", 0.3)  # its own, the shared auto
    assert dataclasses.replace(config, explore_noise=0.1).validate().acting_noise == 0.1
    for field, value in (("eta", 2.0), ("policy_delay", 3), ("init_alpha", 0.5)):
        with pytest.raises(ConfigError, match=f"{field}={value!r} is invalid: it belongs to .*, and "
                                              f"algorithm='{NAME}' does not read it"):
            config_lib.make_config(small(**{field: value}))
    text = " ".join(cli.build_parser("point_mass", NAME).format_help().split())
    assert f"{{{','.join(algorithms.ALGORITHMS)}}}" in text and NAME in text
    assert f"default null, for {NAME} 0.3" in text  # explore_noise's auto, as the algorithm has it
    assert "--actor_lr" in text and "--eta" not in text and "--policy_delay" not in text


def test_a_registered_algorithm_cannot_add_a_field_to_a_built_config():
    @dataclasses.dataclass(frozen=True)
    class Extra:
        loudness: float = setting(1.0, above=0)
        """How loud."""

    with pytest.raises(ValueError, match="loudness, which is not a RunConfig field"):
        algorithms.register(AlgorithmSettings(name="loudest", title="t", learner="m:f", policy="m:f", fields=Extra))
    assert "loudest" not in algorithms.ALGORITHMS
    clash = dataclasses.make_dataclass("Clash", [("policy_delay", int, setting(5, at_least=1))], frozen=True)
    with pytest.raises(ValueError, match="declares policy_delay otherwise than td3 does"):
        algorithms.register(AlgorithmSettings(name="clash", title="t", learner="m:f", policy="m:f", fields=clash))
    with pytest.raises(ValueError, match="only act_with, explore_noise have an algorithm's default"):
        algorithms.register(AlgorithmSettings(name="wrong", title="t", learner="m:f", policy="m:f",
                                              defaults={"discount": 0.9}))
    assert td3_settings.TD3.owns == ("policy_noise", "noise_clip", "policy_delay")


def declared_names(path: pathlib.Path) -> set[str]:
    """The names a module declares: `AlgorithmSettings(name="...")` calls in it."""
    return {keyword.value.value for node in ast.walk(ast.parse(path.read_text()))
            if isinstance(node, ast.Call) and getattr(node.func, "id", None) == "AlgorithmSettings"
            for keyword in node.keywords if keyword.arg == "name" and isinstance(keyword.value, ast.Constant)}


def test_no_algorithm_name_is_written_outside_its_own_settings_module():
    """An algorithm's name, as a string, appears only in the settings module that declares it: the
    config, the trainers, the command line and the registry read the names from the declarations."""
    paths = sorted(PACKAGE.rglob("*.py"))
    declared = {path: declared_names(path) for path in paths}
    assert sorted(set().union(*declared.values())) == sorted(algorithms.ALGORITHMS)  # each is declared
    found = [f"{path.relative_to(PACKAGE)}:{node.lineno} {node.value!r}" for path in paths
             for node in ast.walk(ast.parse(path.read_text()))
             if isinstance(node, ast.Constant) and node.value in algorithms.ALGORITHMS
             and node.value not in declared[path]]
    assert found == []
