"""The Python API writes the run dir the CLI writes: it resumes from either side."""

import json
import pathlib
import subprocess
import sys

import numpy as np
import pytest

import kdac_jax
from kdac_jax import checkpoint, evaluate
from kdac_jax.config import ConfigError, RunConfig
from kdac_jax.metrics_log import read_metrics

from conftest import TINY

ROOT = pathlib.Path(__file__).resolve().parent.parent
FIXTURE = ROOT / "tests" / "fixtures" / f"run_format{checkpoint.STATE_FORMAT}"  # a finished point_mass run

SMALL = {**TINY, "total_steps": 1000, "actor_hidden": (16,), "critic_hidden": (16,),
         "num_quantiles": 4, "mc_samples": 2, "update_ratio": 0.25, "eval_every": 400}


def test_train_resume_and_load_policy_from_python(tmp_path, capfd, monkeypatch):
    seen = []
    monkeypatch.setenv("HOME", str(tmp_path))  # "~/api" is the user's home, never a folder named ~
    summary = kdac_jax.train(SMALL, run_dir="~/api", progress=False, progress_fn=seen.append)
    run_dir = tmp_path / "api"
    assert summary["finished"] and summary["env_steps"] == 1000
    assert json.loads((run_dir / "summary.json").read_text()) == summary
    assert [r["env_steps"] for r in seen] == [r["env_steps"] for r in read_metrics(run_dir)]
    assert (run_dir / "config.yaml").is_file() and not (ROOT / "~").exists()
    assert kdac_jax.train(None, run_dir="~/api", resume=True) == summary  # finished: unchanged

    # the CLI extends the run the API started, and the API reads the result back
    proc = subprocess.run([sys.executable, str(ROOT / "train.py"), "--resume", str(run_dir),
                           "--total_steps", "1400", "--no_progress"], capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert checkpoint.latest_step(run_dir) == 1400
    capfd.readouterr()
    policy, config = kdac_jax.load_policy("~/api")
    # no third-party chatter: absl's "Given directory is read only", Orbax's sharding UserWarning
    assert capfd.readouterr().err == ""
    assert config.total_steps == 1400 and config == kdac_jax.make_config({**SMALL, "total_steps": 1400,
                                                                         "output_dir": str(tmp_path),
                                                                         "run_name": "api"})
    action = np.asarray(policy(np.zeros((3, 2), np.float32)))
    assert action.shape == (3, 2) and np.all(np.abs(action) <= 1.0)


def test_api_refuses_bad_input_before_writing(tmp_path):
    with pytest.raises(ConfigError, match="num_envs=0 is invalid"):
        kdac_jax.train({**SMALL, "num_envs": 0}, run_dir=tmp_path / "bad")
    with pytest.raises(ConfigError, match="resume=True needs the run_dir"):
        kdac_jax.train({}, resume=True)
    assert not (tmp_path / "bad").exists()


@pytest.mark.parametrize("fields, message", [({"eta": -1.0}, "eta=-1.0 is invalid"),
                                             ({"mc_samples": 0}, "mc_samples=0 is invalid")])
def test_a_hand_built_config_is_validated_at_entry(tmp_path, fields, message):
    """RunConfig(...) skips validation; train() does it before anything is compiled or written."""
    config = RunConfig(**{**SMALL, **fields})
    with pytest.raises(ConfigError, match=message):
        kdac_jax.train(config, run_dir=tmp_path / "bad")
    assert not (tmp_path / "bad").exists()


class _Device:
    """A stand-in accelerator with `limit` bytes free to its allocator."""

    platform, device_kind = "gpu", "Test GPU"

    def __init__(self, limit):
        self.limit = limit

    def memory_stats(self):
        return {"bytes_limit": self.limit, "bytes_in_use": self.limit // 4}


def test_a_replay_buffer_too_large_for_the_device_or_the_host_is_refused(monkeypatch):
    import dataclasses

    import jax

    from kdac_jax import api, replay_buffer

    config = RunConfig(**{**TINY, "num_seeds": 3, "buffer_size": 10_000}).validate()
    one = replay_buffer.buffer_bytes(10_000, 2, 2)  # point_mass: 2 observation, 2 action floats
    monkeypatch.setattr(jax, "local_devices", lambda: [_Device(limit=4 * one)])  # 3 of 4 free
    monkeypatch.setattr(api, "host_available_memory", lambda: 100 * one)
    api.check_buffer_fits(config, 1)  # 3 buffers in 3 buffers' room: fits
    api.check_buffer_fits(dataclasses.replace(config, num_seeds=6).validate(), 2)  # 6 over 2 devices
    with pytest.raises(ConfigError, match=r"buffer_size=10,000 is too large here: the replay "
                       r"buffers of 4 agents .* need .* but the Test GPU has .* at most about "
                       r"7,500 transitions per agent fit \(lower buffer_size or num_seeds\)"):
        api.check_buffer_fits(dataclasses.replace(config, num_seeds=4).validate(), 1)
    monkeypatch.setattr(api, "host_available_memory", lambda: 2 * one)  # the checkpoint's copy
    with pytest.raises(ConfigError, match=r"but the host \(where each checkpoint copies it\) has .* or set checkpoint_buffer=false\)"):
        api.check_buffer_fits(config, 1)
    api.check_buffer_fits(dataclasses.replace(config, checkpoint_buffer=False).validate(), 1)


@pytest.mark.parametrize("call, message", [
    (lambda d: kdac_jax.train(42), "config=42 is invalid: must be a dict of config fields"),
    (lambda d: kdac_jax.train(SMALL, run_dir=123), "run_dir=123 is invalid: must be a path"),
    (lambda d: kdac_jax.train(SMALL, run_dir="."), "run_dir='.' is invalid: it must name the run's own folder"),
    (lambda d: kdac_jax.train(SMALL, run_dir=""), "run_dir='' is invalid: it must name the run's own folder"),
    (lambda d: kdac_jax.train(SMALL, run_dir=d / "x", progress_fn=5), "progress_fn=5 is invalid"),
    (lambda d: kdac_jax.load_policy(d, seed_index=0.5), "seed_index=0.5 is invalid: must be an int"),
    (lambda d: kdac_jax.load_policy(d, seed_index="1"), "seed_index='1' is invalid: must be an int"),
    (lambda d: kdac_jax.load_policy(123), "run_dir=123 is invalid: must be a path"),
    (lambda d: kdac_jax.make_config({"env": None}), "env=None is invalid: must be a name"),
    (lambda d: kdac_jax.make_config({"algorithm": 3}), "algorithm=3 is invalid: must be a name"),
])
def test_bad_api_arguments_are_config_errors_naming_the_value(tmp_path, monkeypatch, call, message):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ConfigError) as err:
        call(tmp_path)
    assert message in str(err.value)
    assert not list(tmp_path.iterdir())  # nothing written


def test_the_api_takes_what_the_cli_and_yaml_take():
    config = kdac_jax.make_config({"actor_hidden": [64, 64], "total_steps": 2e6,
                                   "num_envs": np.int64(8), "eta": np.float32(0.5),
                                   "critic_hidden": [np.int64(32)]})
    assert config.actor_hidden == (64, 64) and config.total_steps == 2_000_000
    assert config.num_envs == 8 and type(config.num_envs) is int and config.eta == 0.5
    assert config.critic_hidden == (32,) and type(config.critic_hidden[0]) is int


def test_a_progress_fn_that_raises_stops_the_run_and_its_summary_says_why(tmp_path):
    def broken(record):
        raise RuntimeError("my callback broke")

    with pytest.raises(RuntimeError, match="my callback broke"):
        kdac_jax.train(SMALL, run_dir=tmp_path / "run", progress=False, progress_fn=broken)
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["ended"] == "failed: RuntimeError: my callback broke" and not summary["finished"]


def test_an_api_resume_cannot_move_the_run(tmp_path):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "config.yaml").write_text("env: point_mass\n")
    before = (run_dir / "config.yaml").read_bytes()
    for field in ("output_dir", "run_name"):
        with pytest.raises(ConfigError, match=f"--{field} cannot be combined with --resume: a resumed "
                                              "run stays in its run directory"):
            kdac_jax.train({field: str(tmp_path / "elsewhere")}, run_dir=run_dir, resume=True)
    assert (run_dir / "config.yaml").read_bytes() == before and not (tmp_path / "elsewhere").exists()


@pytest.mark.parametrize("config", [
    {**SMALL, "output_dir": "elsewhere"}, {**SMALL, "run_name": "other"},
    {**SMALL, "output_dir": "runs"},  # given, though it is the default
    RunConfig(**{**SMALL, "run_name": "other"})])
def test_a_config_naming_its_folder_cannot_be_given_with_run_dir(tmp_path, monkeypatch, config):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ConfigError, match=r"(output_dir|run_name)=.* cannot be combined with run_dir"):
        kdac_jax.train(config, run_dir=tmp_path / "run", progress=False)
    assert not list(tmp_path.iterdir())


VALUE_KINDS = {"a list for a tuple": ("actor_hidden", [16, 16], (16, 16)),
               "a numpy int": ("num_envs", np.int64(4), 4),
               "a numpy float": ("eta", np.float32(0.5), 0.5),
               "an integral float for an int": ("total_steps", 1e6, 1_000_000),
               "an int for a float": ("eta", 1, 1.0),
               "a numpy bool": ("checkpoint_buffer", np.bool_(False), False)}
REFUSED_KINDS = {"'' for a number": ("total_steps", ""), "a bool for an int": ("num_envs", True),
                 "a fraction for an int": ("num_envs", 4.5), "a text number": ("eta", "0.5")}


@pytest.mark.parametrize("kind", VALUE_KINDS)
def test_each_kind_of_value_is_taken_alike_on_every_path(tmp_path, kind):
    """make_config, RunConfig(...).validate(), a YAML config file and the CLI's parser give the
    same typed value (RunConfig(...) refused lists and numpy scalars that make_config took)."""
    from kdac_jax import cli
    from kdac_jax import config as config_lib

    name, value, expected = VALUE_KINDS[kind]
    yaml_file = tmp_path / "c.yaml"
    yaml_file.write_text(f"{name}: {json.dumps(_plain(value))}\n")
    flag = json.dumps(_plain(value))
    got = {"make_config": kdac_jax.make_config({name: value}),
           "RunConfig": RunConfig(**{name: value}).validate(),
           "yaml": config_lib.make_config({}, str(yaml_file)),
           "cli": config_lib.make_config(cli.parse_overrides(cli.build_parser().parse_args([f"--{name}", flag])))}
    for path, config in got.items():
        assert getattr(config, name) == expected and type(getattr(config, name)) is type(expected), path


@pytest.mark.parametrize("kind", REFUSED_KINDS)
def test_each_kind_of_bad_value_is_refused_alike_on_every_path(kind):
    name, value = REFUSED_KINDS[kind]
    for build in (lambda: kdac_jax.make_config({name: value}), lambda: RunConfig(**{name: value}).validate()):
        with pytest.raises(ConfigError, match=f"{name}={value!r} has the wrong type"):
            build()


def _plain(value):
    return value.item() if isinstance(value, np.generic) else value


@pytest.mark.parametrize("call, message", [
    (lambda run: kdac_jax.load_policy(run, step=""), "step='' is invalid: must be a checkpoint's env step"),
    (lambda run: kdac_jax.load_policy(run, seed_index=True), "seed_index=True is invalid: must be an int"),
    (lambda run: evaluate.score(run, episodes=0), "episodes=0 is invalid"),
    (lambda run: evaluate.score(run, episodes=""), "episodes='' is invalid"),
    (lambda run: evaluate.score(run, seed=0.5), "seed=0.5 is invalid"),
])
def test_api_functions_refuse_what_a_config_field_refuses(call, message):
    with pytest.raises(ConfigError) as err:
        call(FIXTURE)
    assert message in str(err.value)


def test_api_functions_take_numpy_integers_as_config_fields_do():
    policy, _ = kdac_jax.load_policy(FIXTURE, step=np.int64(400), seed_index=np.int32(0))
    scores = evaluate.score(FIXTURE, episodes=np.int64(1), step=np.int64(400), seed=np.int64(3))
    assert scores["env_steps"] == 400 and scores["episodes"] == 1


def test_a_policy_given_observations_of_the_wrong_width_says_the_width_it_takes():
    from kdac_jax.envs import env_sizes

    policy, config = kdac_jax.load_policy(FIXTURE)
    obs_size, action_size = env_sizes(config)
    assert np.asarray(policy(np.zeros(obs_size, np.float32))).shape == (action_size,)
    for shape in [(obs_size + 2,), (3, obs_size - 1), ()]:
        with pytest.raises(ValueError, match=rf"observations of shape \(.*\) are invalid for this "
                                             rf"policy: point_mass's observations have {obs_size} values"):
            policy(np.zeros(shape, np.float32))
