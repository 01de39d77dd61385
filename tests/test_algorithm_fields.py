"""Each algorithm owns its settings (`config.ALGORITHMS[name].owns`): the table matches what each
learner's code reads (a field it owns changes its traced functions, a field it does not own
changes nothing), and a field of another algorithm is refused, naming the algorithm it belongs
to, from the Python API, a YAML file, the command line and a resume alike."""

import dataclasses

import jax
import jax.numpy as jnp
import pytest

from kdac_jax import algorithms, cli, runner
from kdac_jax import config as config_lib
from kdac_jax.agent import member_hyperparams
from kdac_jax.config import (ALGORITHMS, ConfigError, RunConfig, foreign_fields, make_config, owners,
                             spoken_list)
from kdac_jax.learner import Step
from kdac_jax.run_dir import resume_config

from conftest import cli_flags, random_transitions, tiny

OTHER_VALUE = {"num_quantiles": 6, "quantile_head": "monotone", "k_decay": 0.2, "mc_samples": 2,
               "mc_noise_mean": 0.05, "mc_noise_std": 0.2, "mc_clip_actions": False,
               "target_dtype": "bfloat16", "kl_regularization": False, "huber_kappa": 2.0,
               "policy_noise": 0.3, "noise_clip": 0.25, "policy_delay": 3, "init_alpha": 0.5,
               "alpha_lr": 1e-3, "num_critics": 3, "drop_share": 0.25, "sort_kernel": "cuda",
               "target_kernel": "xla", "target_mlp": "pallas_interpret", "eta": 0.5, "k_start": 0.2,
               "k_end": 0.05}
"""A valid value other than the default for every field that only some algorithms read."""
SHARED_TRACED_VALUE = {"actor_lr": 1e-3, "critic_lr": 1e-4, "discount": 0.9, "target_smoothing": 0.05,
                       "explore_noise": 0.3}
"""A valid value other than the default for every shared field a learner takes traced."""
ON_A_GPU_ONLY = {"sort_kernel", "target_kernel"}
"""KDAC's kernel choices change nothing on a CPU (tests/test_cuda_sort.py and
tests/test_fused_target.py test what they choose)."""


def traced_functions(config) -> str:
    """The jaxprs of a learner's init, update and act for `config`, as text: what its code computes
    with these settings (traced fields enter as hparams, not as constants)."""
    learner = algorithms.make_learner(config, 3, 2)
    key = jax.random.PRNGKey(0)
    step, hparams = Step.at(env_steps=4), member_hyperparams(config)
    state = learner.init(key, hparams)
    batch = random_transitions(key, config.batch_size, 3, 2)
    return "\n".join(str(jax.make_jaxpr(f)(*args)) for f, args in (
        (learner.init, (key, hparams)), (learner.update, (state, batch, key, step, hparams)),
        (learner.act, (state, jnp.zeros((4, 3)), key, hparams))))


def small(algorithm: str) -> RunConfig:
    """Tiny sizes (two critic layers: what target_mlp=pallas_interpret takes), with the algorithm's
    own acting defaults."""
    return make_config(tiny(dict(algorithm=algorithm, batch_size=8, actor_hidden=(8,), critic_hidden=(8, 8))))


def test_every_field_only_some_algorithms_read_has_a_value_to_try():
    assert {f for f in config_lib.field_names() if owners(f)} == set(OTHER_VALUE)
    for field, value in OTHER_VALUE.items():
        assert value != RunConfig.__dataclass_fields__[field].default, field


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_the_table_is_what_the_learner_reads(algorithm):
    """Setting every field the algorithm does not own (bypassing the check) traces the same
    functions; setting one it owns traces different ones."""
    base = small(algorithm)
    reference = traced_functions(base)
    foreign = {f: OTHER_VALUE[f] for f in foreign_fields(algorithm)}
    assert traced_functions(dataclasses.replace(base, **foreign)) == reference, sorted(foreign)
    fields = ALGORITHMS[algorithm]
    for field in set(fields.owns) - set(fields.traced) - ON_A_GPU_ONLY:
        changed = dataclasses.replace(base, **{field: OTHER_VALUE[field]})
        assert traced_functions(changed) != reference, field
    # the traced fields, its own and the shared ones, reach the learner as the agent's hparams:
    # another value traces the same functions (the program is shared) and changes the hparams
    values = {**OTHER_VALUE, **SHARED_TRACED_VALUE}
    assert set(base.sweepable) == set(fields.traced) | set(algorithms.SHARED_TRACED) | (
        set() if fields.samples_actions else {"explore_noise"})
    for field in base.sweepable:
        changed = dataclasses.replace(base, **{field: values[field]})
        assert member_hyperparams(changed)[field] == pytest.approx(values[field]), field
        assert traced_functions(changed) == reference, field


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_another_algorithms_field_is_refused_naming_its_owner(algorithm):
    for field in foreign_fields(algorithm):
        with pytest.raises(ConfigError, match=rf"^{field}=.* is invalid: it belongs to "
                                              rf"{spoken_list(owners(field))}, and "
                                              rf"algorithm='{algorithm}' does not read it"):
            make_config({"env": "point_mass", "algorithm": algorithm, field: OTHER_VALUE[field]})
    for field in ALGORITHMS[algorithm].owns:
        if field not in ON_A_GPU_ONLY:
            make_config({"env": "point_mass", "algorithm": algorithm, field: OTHER_VALUE[field]})


def test_an_env_presets_kdac_values_are_dropped_for_another_algorithm_and_kept_for_kdac():
    assert make_config({"env": "halfcheetah"}).eta == 0.5
    td3 = make_config({"env": "halfcheetah", "algorithm": "td3"})
    assert td3.eta == RunConfig.eta and td3.acting_actor == "online"  # TD3's own acting
    # a KDAC config switched to TD3 by hand keeps KDAC's eta: refused, not silently ignored
    with pytest.raises(ConfigError, match="eta=0.5 is invalid: it belongs to kdac"):
        dataclasses.replace(make_config({"env": "halfcheetah"}), algorithm="td3").validate()


def traced_act(config) -> str:
    learner = algorithms.make_learner(config, 3, 2)
    key = jax.random.PRNGKey(0)
    hparams = member_hyperparams(config)
    return str(jax.make_jaxpr(learner.act)(learner.init(key, hparams), jnp.zeros((4, 3)), key, hparams))


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_an_algorithms_acting_defaults_hold_however_the_config_is_made(algorithm):
    """Flags/YAML (make_config), the dataclass itself and dataclasses.replace from another
    algorithm's config all act as the algorithm does (KDAC: its target actor, no noise; DDPG, TD3,
    SDPG: the online actor with N(0, 0.1); SAC, TQC: sampling), and act as the explicit settings."""
    expected = (config_lib.algorithm_default(algorithm, "act_with"), config_lib.algorithm_default(algorithm, "explore_noise"))
    assert expected == {"kdac": ("target", 0.0), "sac": ("online", 0.0),
                        "tqc": ("online", 0.0)}.get(algorithm, ("online", 0.1))
    made = [make_config(tiny({"algorithm": algorithm})), RunConfig(**tiny({"algorithm": algorithm})).validate(),
            dataclasses.replace(make_config(tiny({"algorithm": "ddpg"})), algorithm=algorithm).validate()]
    for config in made:
        assert (config.acting_actor, config.acting_noise) == expected
    explicit = dataclasses.replace(made[2], act_with=expected[0], explore_noise=expected[1]).validate()
    assert traced_act(made[2]) == traced_act(explicit)
    if not ALGORITHMS[algorithm].samples_actions:  # the check can fail: other acting traces another act
        other = "online" if expected[0] == "target" else "target"
        assert traced_act(made[2]) != traced_act(dataclasses.replace(explicit, act_with=other))


def test_refused_from_a_yaml_file_and_the_command_line(tmp_path, capsys):
    path = tmp_path / "td3.yaml"
    path.write_text("algorithm: td3\npolicy_delay: 3\nmc_samples: 10\n")
    with pytest.raises(ConfigError, match="mc_samples=10 is invalid: it belongs to kdac"):
        make_config({"env": "point_mass"}, config_file=path)
    assert cli.main([*cli_flags(algorithm="td3", init_alpha=2.0), "--output_dir", str(tmp_path)]) == 2
    assert "init_alpha=2.0 is invalid: it belongs to sac and tqc, and algorithm='td3'" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == [path]  # nothing written


def test_refused_by_a_resume_and_a_saved_foreign_value_loads_at_its_default(tmp_path):
    config = make_config(tiny(dict(algorithm="sac", output_dir=str(tmp_path), run_name="sac")))
    run_dir = runner.new_run_dir(config)
    saved = (run_dir / "config.yaml").read_text()
    with pytest.raises(ConfigError, match="policy_noise=0.3 is invalid: it belongs to td3"):
        resume_config(run_dir, {"policy_noise": 0.3})
    assert (run_dir / "config.yaml").read_text() == saved
    # a config.yaml written before algorithms owned their fields (a baseline on a preset env
    # recorded the preset's KDAC values, which did nothing) still loads
    old = {**config_lib.to_dict(config), "eta": 0.5, "mc_samples": 10}
    assert config_lib.from_saved(old) == config
    with pytest.raises(ConfigError, match="eta=0.5 is invalid"):
        config_lib.from_dict(old)


def test_help_for_an_algorithm_lists_its_fields_alone():
    everything = cli.build_parser().format_help()
    td3 = cli.build_parser(algorithm="td3").format_help()
    for flag in ("--eta", "--mc_samples", "--policy_delay", "--init_alpha", "--num_critics"):
        assert flag in everything, flag
    assert "--policy_delay" in td3
    assert "for td3 'online'" in " ".join(td3.split()) and "read by td3" in " ".join(td3.split())
    for field in foreign_fields("td3"):
        assert f"--{field} " not in td3 and f"--{field}\n" not in td3, field
    # the refused flags still parse, so that the config's check can name their owner
    assert cli.build_parser(algorithm="td3").parse_args(["--eta", "2"]).eta == "2"


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_another_algorithms_field_given_at_its_default_is_refused_too(algorithm, tmp_path):
    """Whether it was given, not whether it differs from the default: `--algorithm td3 --eta 1.0`
    is refused as `--eta 0.5` is (flags and the API's fields; a resume's flags: the bad-input
    catalogue). A config file may hold it at its default: a run's config.yaml lists every field."""
    for field in foreign_fields(algorithm):
        default = RunConfig.__dataclass_fields__[field].default
        message = rf"^{field}={default!r} is invalid: it belongs to {spoken_list(owners(field))}"
        with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace(")", r"\)")):
            make_config({"env": "point_mass", "algorithm": algorithm, field: default})
        (tmp_path / "c.yaml").write_text(f"{field}: {yaml_value(default)}\n")
        assert getattr(make_config({"env": "point_mass", "algorithm": algorithm}, tmp_path / "c.yaml"),
                       field) == default


def yaml_value(value) -> str:
    return "null" if value is None else str(value).lower() if isinstance(value, bool) else repr(value)


def test_owners_in_a_refusal_read_as_a_sentence_for_any_number_of_them():
    assert [spoken_list(names) for names in (["kdac"], ["sac", "tqc"], ["kdac", "tqc", "sdpg"])] == [
        "kdac", "sac and tqc", "kdac, tqc and sdpg"]
    with pytest.raises(ConfigError, match="num_quantiles=8 is invalid: it belongs to kdac, tqc and sdpg, "
                                          "and algorithm='td3' does not read it"):
        make_config({"env": "point_mass", "algorithm": "td3", "num_quantiles": 8})


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_an_algorithm_that_samples_its_actions_takes_no_noise_and_no_target_actor(algorithm):
    """Read from the registry (`samples_actions`), so a new stochastic algorithm gets the refusal
    by declaring it: no name list in the validation to join by hand."""
    noisy = {"env": "point_mass", "algorithm": algorithm, "explore_noise": 0.1}
    if ALGORITHMS[algorithm].samples_actions:
        with pytest.raises(ConfigError, match=f"explore_noise=0.1 is invalid: must be 0 for algorithm={algorithm}"):
            make_config(noisy)
        with pytest.raises(ConfigError, match="act_with=.target. is invalid: must be online or auto"):
            make_config({"env": "point_mass", "algorithm": algorithm, "act_with": "target"})
    else:
        assert make_config(noisy).acting_noise == 0.1
