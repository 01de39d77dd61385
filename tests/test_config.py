"""Config: presets, overrides, and one clear error per bad value, before anything compiles."""

import pathlib
import re

import pytest

from kdac_jax.config import ConfigError, RunConfig, load_yaml, make_config, parse_value

from conftest import tiny_config

ROOT = pathlib.Path(__file__).resolve().parent.parent


def test_paper_presets():
    ant = make_config({"env": "ant"})
    assert (ant.eta, ant.k_start, ant.k_end, ant.k_decay) == (1.0, 0.1, 0.01, 0.4)
    cheetah = make_config({"env": "halfcheetah"})
    assert (cheetah.eta, cheetah.k_start, cheetah.k_end, cheetah.k_decay) == (0.5, 0.1, 0.01, 0.4)
    walker = make_config({"env": "walker2d"})
    assert (walker.eta, walker.k_start, walker.k_end, walker.k_decay) == (1.0, 0.2, 0.01, 0.1)
    for c in (ant, cheetah, walker):  # Table II
        assert (c.num_quantiles, c.mc_samples, c.mc_noise_std, c.batch_size) == (200, 50, 0.1, 256)
        assert (c.actor_lr, c.critic_lr, c.discount, c.target_smoothing) == (3e-4, 3e-4, 0.99, 0.005)
        assert (c.buffer_size, c.warmup_steps, c.actor_hidden) == (1_000_000, 10_000, (256, 256))
        assert c.update_ratio == 1.0 and c.updates_per_env_step == c.num_envs


def test_overrides_beat_presets_and_are_typed():
    config = make_config({"env": "ant", "eta": 2.0, "num_envs": 16,
                          "critic_hidden": parse_value("critic_hidden", "[8, 8]")})
    assert config.eta == 2.0 and config.num_envs == 16 and config.critic_hidden == (8, 8)
    assert parse_value("eta", "3") == 3.0 and isinstance(parse_value("eta", "3"), float)
    assert parse_value("kl_regularization", "false") is False


BAD = [
    ({"num_quantiles": 0}, "num_quantiles=0 is invalid: must be a positive integer"),
    ({"num_quantiles": -3}, "num_quantiles=-3"),
    ({"k_start": 1.0}, r"k_start=1.0 is invalid: must be in \[0, 1\)"),
    ({"k_start": -0.1}, "k_start=-0.1"),
    ({"k_start": 0.01, "k_end": 0.1}, "k_end=0.1 is invalid: must be <= k_start=0.01"),
    ({"k_decay": 0.0}, "k_decay=0.0 is invalid: must be > 0"),
    ({"eta": 0.0}, "eta=0.0 is invalid: must be > 0"),
    ({"eta": -1.0}, "eta=-1.0"),
    ({"mc_samples": 0}, "mc_samples=0 is invalid"),
    ({"batch_size": 0}, "batch_size=0 is invalid"),
    ({"num_envs": 0}, "num_envs=0 is invalid"),
    ({"total_steps": -5}, "total_steps=-5 is invalid"),
    ({"batch_size": 512, "warmup_steps": 100}, "warmup_steps=100 is invalid: must be >= batch_size=512"),
    ({"buffer_size": 16, "batch_size": 32}, "buffer_size=16 is invalid: must be >= batch_size=32"),
    ({"update_ratio": 0.3}, "update_ratio=0.3 is invalid: update_ratio \\* num_envs"),
    ({"discount": 1.5}, "discount=1.5"),
    ({"num_quantiles": 2.5}, "num_quantiles=2.5 has the wrong type: expected int"),
    ({"eta": "big"}, "eta='big' has the wrong type: expected float"),
    ({"actor_hidden": (0, 4)}, "actor_hidden"),
    ({"warmup_steps": 5000}, "warmup_steps=5000 is invalid: must be < total_steps=4000"),
    ({"target_dtype": "float16"}, "target_dtype='float16' is invalid: must be one of float32, bfloat16"),
    ({"matmul_dtype": "float16"}, "matmul_dtype='float16' is invalid: must be one of float32, bfloat16"),
    ({"quantile_head": "sorted"}, "quantile_head='sorted' is invalid: must be one of free, monotone"),
    ({"sort_kernel": "cuda", "num_quantiles": 600},
     "num_quantiles=600 is invalid: must be <= 512 with sort_kernel=cuda"),
    ({"sort_kernel": "cuda", "quantile_head": "monotone"},
     "sort_kernel='cuda' is invalid: must be auto or xla with quantile_head=monotone"),
    ({"eta": float("inf")}, "eta=inf is invalid: must be finite"),
    ({"actor_lr": float("nan")}, "actor_lr=nan is invalid: must be finite"),
    ({"act_with": "both"}, "act_with='both' is invalid: must be one of auto, target, online"),
    ({"explore_noise": "some"}, "explore_noise='some' has the wrong type: expected float or null"),
    ({"explore_noise": -0.1}, r"explore_noise=-0.1 is invalid: must be >= 0 \(or null: the algorithm's\)"),
    ({"total_steps": 3_000_000_000}, "total_steps=3000000000 is invalid: must be <= 2,147,483,443"),
    ({"buffer_size": 2**31}, "buffer_size=2147483648 is invalid: must be <= 2,147,483,643"),
    ({"seed": 99999999999999999999}, "seed=99999999999999999999 is invalid: must be in"),
]


def test_yaml_numbers_in_exponent_form_are_numbers(tmp_path):
    assert parse_value("actor_lr", "3e-4") == 3e-4 and parse_value("actor_lr", "1.0e30") == 1e30
    assert parse_value("total_steps", "1e6") == 1_000_000
    assert isinstance(parse_value("total_steps", "1e6"), int)
    path = tmp_path / "c.yaml"
    path.write_text("critic_lr: 1e-3\ntotal_steps: 2e4\n")
    config = make_config({"env": "point_mass"}, config_file=path)
    assert config.critic_lr == 1e-3 and config.total_steps == 20_000


@pytest.mark.parametrize("override,message", BAD)
def test_bad_values_name_field_and_range(override, message):
    with pytest.raises(ConfigError, match=message):
        tiny_config(**override)


def test_a_folder_field_starting_with_a_tilde_is_in_the_home_folder(tmp_path, monkeypatch):
    """`--output_dir=~/runs` reaches Python unexpanded (no shell expands a tilde after `=`), as a
    YAML file's or the API's `~` does: the user's home, not a new folder named `~`."""
    monkeypatch.setenv("HOME", str(tmp_path))
    config = make_config({"output_dir": "~/runs", "compilation_cache_dir": "~/cache"})
    assert (config.output_dir, config.compilation_cache_dir) == (str(tmp_path / "runs"), str(tmp_path / "cache"))
    path = tmp_path / "c.yaml"
    path.write_text("output_dir: ~/from_yaml\n")
    assert make_config({}, path).output_dir == str(tmp_path / "from_yaml")
    assert make_config({"output_dir": "runs/~x"}).output_dir == "runs/~x"  # only a leading ~
    assert make_config({"run_name": "~x"}).run_name == "~x"  # a name, not a folder path


def test_a_mistyped_name_gets_the_closest_known_one():
    from kdac_jax.config import closest_name

    known = ["ant", "halfcheetah", "HalfCheetah-v5", "Walker2d-v5"]
    assert closest_name("antt", known) == "ant" and closest_name("Ant", known) == "ant"
    assert closest_name("halfcheetah-v5", known) == "HalfCheetah-v5"  # case aside
    assert closest_name("HalfCheetah-v9", known) == "HalfCheetah-v5"
    assert closest_name("zzzzzz", known) is None


def test_unknown_fields_and_yaml_keys_are_errors(tmp_path):
    with pytest.raises(ConfigError, match="unknown config fields \\['etaa'\\]"):
        make_config({"etaa": 1.0})
    with pytest.raises(ConfigError, match="unknown config field 'etaa'"):
        parse_value("etaa", "1")
    path = tmp_path / "c.yaml"
    path.write_text("env: ant\nnum_quantile: 10\n")
    with pytest.raises(ConfigError, match="unknown keys \\['num_quantile'\\]"):
        load_yaml(path)
    # a near miss is named with the field it is close to; a name close to none gets no guess
    with pytest.raises(ConfigError, match="'num_quantile': did you mean num_quantiles\\?"):
        load_yaml(path)
    with pytest.raises(ConfigError, match="'num_env': did you mean num_envs\\?"):
        make_config({"num_env": 4})
    with pytest.raises(ConfigError) as refused:
        make_config({"zzzzzz": 4})
    assert "did you mean" not in str(refused.value)
    path.write_text("env: [ant\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_yaml(path)
    with pytest.raises(ConfigError, match="does not exist"):
        load_yaml(tmp_path / "missing.yaml")


def test_config_is_frozen():
    with pytest.raises(Exception):
        RunConfig().eta = 3.0


def test_unclipped_from_is_where_eq_23_reaches_zero():
    from kdac_jax import losses
    from kdac_jax.algorithms.kdac_settings import unclipped_from

    config = tiny_config(num_quantiles=25, k_start=0.1, k_end=0.01, k_decay=0.4, total_steps=100_000)
    start = unclipped_from(config)
    assert abs(start - 0.6 / 0.9 * 0.4) < 1e-9  # about 27 % of the run
    k = lambda t: int(losses.num_clipped_quantiles(t, 100_000, 25, 0.1, 0.01, 0.4))
    assert k(int(start * 100_000) - 100) == 1 and k(int(start * 100_000) + 100) == 0
    assert unclipped_from(tiny_config(num_quantiles=200, k_start=0.1, k_end=0.01)) is None
    assert unclipped_from(tiny_config(num_quantiles=4, k_start=0.1, k_end=0.01)) == 0.0
    assert unclipped_from(tiny_config(num_quantiles=25, k_start=0.1, k_end=0.0)) is None


@pytest.mark.parametrize("text", ["exp #3", "null", "~", "2024", "yes", "[a]"])
def test_text_fields_take_the_text_as_given(text):
    assert parse_value("run_name", text) == text
    assert make_config({"env": "point_mass", "run_name": text}).run_name == text


def test_sweep_settings_never_share_a_folder():
    """Values that %g would print alike get their exact repr; values equal in float32 are refused."""
    from kdac_jax.config import setting_label

    config = make_config({"env": "point_mass", "sweep": "eta=0.1234561,0.1234562,2"})
    labels = [setting_label(s) for s in config.sweep_settings()]
    assert labels == ["eta=0.1234561", "eta=0.1234562", "eta=2"]
    with pytest.raises(ConfigError, match="repeats a value .values equal in float32"):
        make_config({"env": "point_mass", "sweep": "eta=0.1,0.100000001"})


def test_the_demo_preset_clips_a_quantile_all_run_long():
    """The point_mass demo's own preset never hits K = 0 (no 'clips no quantile' warning)."""
    from kdac_jax.algorithms.kdac_settings import unclipped_from

    config = make_config({"env": "point_mass"})
    assert unclipped_from(config) is None and int(config.k_end * config.num_quantiles) >= 1


def test_an_algorithms_acting_defaults_and_refusals():
    """An algorithm's acting defaults fill what the config leaves at auto / null, a flag wins over
    them; bad choices are refused naming the value and what is allowed."""
    td3 = make_config({"env": "ant", "algorithm": "td3"})
    assert (td3.act_with, td3.explore_noise) == ("auto", None)  # what config.yaml records
    assert (td3.acting_actor, td3.acting_noise, td3.eta) == ("online", 0.1, 1.0)  # env preset kept
    assert make_config({"algorithm": "td3", "explore_noise": 0.3}).acting_noise == 0.3  # flag wins
    assert make_config({"algorithm": "td3", "explore_noise": 0}).acting_noise == 0.0
    assert make_config({"act_with": "online"}).acting_actor == "online"
    assert make_config({"algorithm": "sac"}).acting_actor == "online"
    assert make_config({"algorithm": "sac", "act_with": "online"}).acting_noise == 0.0
    with pytest.raises(ConfigError, match=r"algorithm='ppo' is invalid: must be one of kdac, ddpg, "
                                          r"td3, sac, tqc"):
        make_config({"algorithm": "ppo"})
    with pytest.raises(ConfigError, match=r"explore_noise=0.1 is invalid: must be 0 for "
                                          r"algorithm=sac, which explores by sampling"):
        make_config({"algorithm": "sac", "explore_noise": 0.1})
    with pytest.raises(ConfigError, match=r"act_with='target' is invalid: must be online or auto for "
                                          r"algorithm=tqc"):
        make_config({"algorithm": "tqc", "act_with": "target"})
    with pytest.raises(ConfigError, match=r"sweep='eta=0.1,1' is invalid: .*names among actor_lr, "
                                          r"critic_lr, discount, target_smoothing, explore_noise "
                                          r"\(eta: algorithm=ddpg does not read it\)"):
        make_config({"algorithm": "ddpg", "sweep": "eta=0.1,1"})
    from kdac_jax import algorithms

    for name in (*algorithms.SHARED_SIZES, *algorithms.ALGORITHMS["tqc"].size_fields):  # one list of sizes
        value = "[8],[16]" if name.endswith("hidden") else "2,4"
        with pytest.raises(ConfigError, match=rf"\({name}: it sizes the update's arrays, and a sweep's"):
            make_config({"algorithm": "tqc", "sweep": f"{name}={value}"})
    with pytest.raises(ConfigError, match=r"\(warmup_steps: it shapes the compiled program"):
        make_config({"algorithm": "tqc", "sweep": "warmup_steps=4,8"})
    with pytest.raises(ConfigError, match=r"policy_delay=0 is invalid: must be a positive integer"):
        make_config({"algorithm": "td3", "policy_delay": 0})


@pytest.mark.parametrize("num_envs, ratio, hint", [
    (3, 0.5, "num_envs must be a multiple of 2 (e.g. 2 or 4), or change update_ratio"),
    (64, 0.3, "num_envs must be a multiple of 10 (e.g. 60 or 70), or change update_ratio"),
    (1, 0.25, "num_envs must be a multiple of 4 (e.g. 4), or change update_ratio")])
def test_a_fractional_update_count_says_which_num_envs_would_do(num_envs, ratio, hint):
    with pytest.raises(ConfigError, match=re.escape(
            f"update_ratio * num_envs (num_envs={num_envs}) must be a whole number >= 1; with "
            f"update_ratio={ratio:g}, {hint}")):
        make_config({"env": "point_mass", "num_envs": num_envs, "update_ratio": ratio})


def test_a_gym_env_keeps_its_registered_time_limit():
    """Pendulum-v1 registers 200 steps: that is its episodes' limit unless a preset or flag sets
    one (brax envs and unregistered limits: 1000)."""
    assert RunConfig(env="gym:Pendulum-v1").time_limit == 200
    assert make_config({"env": "gym:Pendulum-v1"}).time_limit == 200
    assert make_config({"env": "gym:Pendulum-v1", "episode_length": 500}).time_limit == 500
    assert make_config({"env": "gym:BipedalWalker-v3"}).time_limit == 1600  # its preset's, = registered
    assert make_config({"env": "ant"}).time_limit == 1000
    assert make_config({"env": "point_mass"}).time_limit == 50  # its preset's
    assert parse_value("episode_length", "null") is None
    with pytest.raises(ConfigError, match="episode_length=0 is invalid: must be a positive integer"):
        make_config({"env": "gym:Pendulum-v1", "episode_length": 0})


def test_a_time_limit_that_replaces_the_registered_one_is_announced(capsys):
    from kdac_jax import runner

    runner._warn_about(make_config({"env": "gym:Pendulum-v1", "episode_length": 1000}))
    assert ("episode_length=1000 replaces gym:Pendulum-v1's registered time limit of 200 steps"
            in capsys.readouterr().err)
    runner._warn_about(make_config({"env": "gym:Pendulum-v1"}))
    runner._warn_about(make_config({"env": "gym:Ant-v5"}))  # its preset's 1000 is its registered one
    assert "replaces" not in capsys.readouterr().err


def test_a_warmup_below_the_batch_says_what_to_set():
    with pytest.raises(ConfigError, match=re.escape(
            "warmup_steps=100 is invalid: must be >= batch_size=256 so the first batch can be "
            "sampled: set warmup_steps >= 256, or batch_size <= 100")):
        make_config({"env": "gym:Pendulum-v1", "warmup_steps": 100, "num_envs": 1})


def test_a_recipe_is_asked_for_by_name_and_a_slow_cpu_names_it(tmp_path, monkeypatch):
    """--config ant_cpu: the ant preset sized for a CPU; a file of that name, where one exists, wins;
    a slow CPU run of ant names the recipe in its estimate."""
    from kdac_jax import runner

    config = make_config({}, "ant_cpu")
    assert (config.env, config.num_envs, config.update_ratio, config.num_quantiles,
            config.mc_samples, config.total_steps) == ("ant", 16, 0.25, 100, 10, 200_000)
    assert config.eta == 1.0 and config.k_start == 0.1  # the ant preset below it
    monkeypatch.chdir(tmp_path)
    (tmp_path / "ant_cpu").write_text("num_envs: 8\n")
    assert make_config({}, "ant_cpu").num_envs == 8
    with pytest.raises(ConfigError, match=r"'nope' does not exist \(the shipped recipes, given by "
                                          r"name: ant_cpu\)"):
        make_config({}, "nope")
    line = runner._slow_device_line(make_config({"env": "ant"}), 3.0, 1, 100)
    assert line.endswith("; ant sized for a CPU: python train.py --config ant_cpu")
    assert "--config" not in runner._slow_device_line(make_config({"env": "halfcheetah"}), 3.0, 1, 100)
    monkeypatch.chdir(ROOT)  # where no file is named ant_cpu: the recipe's run is not sent to itself
    assert "--config" not in runner._slow_device_line(make_config({}, "ant_cpu"), 3.0, 1, 100)


@pytest.mark.parametrize("fields", [
    {}, {"env": "point_mass"}, {"env": "point_mass", "num_envs": 4, "warmup_steps": 198, "log_every": 250,
                                "eval_every": 500, "checkpoint_every": 700, "total_steps": 2000},
    {"env": "point_mass", "num_envs": 8, "log_every": 3, "eval_every": 7, "total_steps": 100_000},
    {"env": "point_mass", "num_envs": 2, "log_every": 1000, "eval_every": 300, "total_steps": 9_001}])
def test_the_announced_event_steps_are_the_runners(fields):
    """steps_crossing (what the start announces) against the runner's own rule over the run's
    chunks: an event at each record that crosses a multiple of the interval."""
    config = make_config(fields)
    step = config.warmup_env_steps * config.num_envs
    records = []
    for length in config.chunk_lengths(step):
        step += length * config.num_envs
        records.append(step)
    for every in (config.eval_every, config.checkpoint_every):
        before, crossed = config.warmup_env_steps * config.num_envs, []
        for record in records:
            if record // every > before // every:
                crossed.append(record)
            before = record
        assert config.steps_crossing(every, 5) == crossed[:5]
