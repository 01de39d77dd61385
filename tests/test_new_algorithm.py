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
    """DDPG's learner under a test name, exploring with N(0, 0.3) where the config leaves it, with
    its own discount and update ratio."""
    settings = algorithms.register(AlgorithmSettings(
        name=NAME, title="DDPG with louder exploration (a test's)",
        learner="kdac_jax.algorithms.td3:make_ddpg_learner", policy="kdac_jax.algorithms.td3:make_policy",
        defaults={"explore_noise": 0.3, "discount": 0.95, "update_ratio": 0.25}))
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
    saved = config_lib.load_yaml(run_dir / "config.yaml")
    assert (saved["algorithm"], saved["discount"], saved["update_ratio"]) == (NAME, 0.95, 0.5)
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
    assert f"(default 0.99, for {NAME} 0.95: its own, over any env preset;" in text
    assert "--actor_lr" in text and "--eta" not in text and "--policy_delay" not in text


def test_an_algorithm_s_own_defaults_sit_over_the_env_preset_and_under_what_is_given(loud_ddpg, tmp_path):
    """Its defaults for shared fields: over the field's default and the env preset's value (the
    point_mass preset's update_ratio is 0.5), under a config file, a flag or a field given in
    Python; `RunConfig(algorithm=...)` takes them too; another algorithm's config does not."""
    made = config_lib.make_config({"algorithm": NAME, "env": "point_mass"})
    assert (made.discount, made.update_ratio, made.batch_size) == (0.95, 0.25, 64)  # batch: the preset's
    assert config_lib.make_config({"algorithm": td3_settings.DDPG.name, "env": "point_mass"}).update_ratio == 0.5
    given = config_lib.make_config(small())  # TINY gives update_ratio 0.5
    assert (given.discount, given.update_ratio) == (0.95, 0.5)
    recipe = tmp_path / "recipe.yaml"
    recipe.write_text("update_ratio: 1.0\n")
    from_file = config_lib.make_config({"algorithm": NAME, "env": "point_mass"}, config_file=recipe)
    assert from_file.update_ratio == 1.0
    assert config_lib.RunConfig(algorithm=NAME).discount == 0.95
    assert config_lib.RunConfig(algorithm=NAME, discount=0.9).discount == 0.9
    assert config_lib.RunConfig().discount == 0.99 and config_lib.RunConfig(algorithm=td3_settings.DDPG.name).discount == 0.99
    args = cli.build_parser("point_mass", NAME).parse_args(["--algorithm", NAME])
    assert cli.parse_overrides(args) == {"algorithm": NAME}  # the flags pass only what is given


def test_an_algorithm_may_give_its_own_default_to_a_field_another_declares_too():
    """TQC's num_critics (5) under another algorithm's own default (3), as REDQ would give 10."""
    from kdac_jax.algorithms.tqc_settings import SETTINGS as TQC

    algorithms.register(dataclasses.replace(TQC, name="tqc_three", defaults={**TQC.defaults, "num_critics": 3}))
    try:
        assert config_lib.make_config({"algorithm": "tqc_three", "env": "point_mass"}).num_critics == 3
        assert config_lib.make_config({"algorithm": TQC.name, "env": "point_mass"}).num_critics == 5
        assert config_lib.RunConfig(algorithm="tqc_three", num_critics=4).validate().num_critics == 4
    finally:
        algorithms.unregister("tqc_three")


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
    for defaults, message in (({"env": "ant"}, r"defaults for \['env'\]: an algorithm's defaults are "
                                                 "for the fields it reads"),
                              ({"eta": 2.0}, r"defaults for \['eta'\]"),  # KDAC's, not its own
                              ({"update_ratio": -1.0}, "its default update_ratio=-1.0 is invalid: must be > 0")):
        with pytest.raises(ValueError, match=message):
            algorithms.register(AlgorithmSettings(name="wrong", title="t", learner="m:f", policy="m:f",
                                                  defaults=defaults))
        assert "wrong" not in algorithms.ALGORITHMS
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
