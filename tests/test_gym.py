"""The host-side gymnasium path: the paper's own tasks through the same CLI, logs, checkpoints and
evaluation as the MJX path, with truncation handled the same way."""

import json

import numpy as np
import pytest

from kdac_jax import checkpoint, config as config_lib, runner
from kdac_jax.cli import main
from kdac_jax.config import ConfigError, foreign_fields, make_config
from kdac_jax.envs import check_env_name
from kdac_jax.host_envs import HostVectorEnv
from kdac_jax.metrics_log import read_metrics
from kdac_jax.trainer import initial_key, make_train

from conftest import TraceCounter, critic_updates

pytest.importorskip("gymnasium")

TINY = dict(total_steps=600, warmup_steps=200, num_quantiles=8, mc_samples=4, batch_size=32,
            actor_hidden=(32, 32), critic_hidden=(32, 32), log_every=100, eval_every=300,
            eval_episodes=2, episode_length=100, buffer_size=5000, checkpoint_every=300,
            discount=0.9)


def flags(values: dict) -> list[str]:
    return [f"--{k}={list(v) if isinstance(v, tuple) else v}" for k, v in values.items()]


@pytest.mark.parametrize("env, algorithm", [("gym:Swimmer-v5", "kdac"),
                                            ("gym:BipedalWalker-v3", "kdac"),
                                            ("gym:Swimmer-v5", "sac")])  # a sampling actor on the host
def test_cli_run_logs_evaluates_checkpoints_and_exports(env, algorithm, tmp_path, capsys):
    code = main(["--env", env, "--algorithm", algorithm, *flags({k: v for k, v in TINY.items() if k not in foreign_fields(algorithm)}), "--output_dir",
                 str(tmp_path), "--run_name", "r", "--no_progress"])
    assert code == 0, capsys.readouterr().err
    run_dir = tmp_path / "r"
    records = read_metrics(run_dir)
    assert [r["env_steps"] for r in records] == [300, 400, 500, 600]  # after the 200-step warmup
    last = records[-1]
    for key in ("training/critic_loss", "training/actor_loss", "eval/episode_return",
                "eval/q_estimate", "eval/true_return", "eval/q_bias"):
        assert np.isfinite(last[key]), key
    assert last["eval/q_bias_states"] > 0  # discount 0.9: states far enough from the time limit
    assert json.loads((run_dir / "summary.json").read_text())["finished"] is True
    policy, config = checkpoint.load_policy(run_dir)
    trainer_sizes = {"gym:Swimmer-v5": (8, 2), "gym:BipedalWalker-v3": (24, 4)}[env]
    action = policy(np.zeros((3, trainer_sizes[0]), np.float32))
    assert config.env == env and action.shape == (3, trainer_sizes[1])
    assert np.all(np.abs(np.asarray(action)) <= 1.0)


def test_truncation_keeps_the_true_next_obs_and_bootstraps():
    venv = HostVectorEnv("gym:Swimmer-v5", 2, episode_length=5, seed=0)
    for t in range(5):
        before = venv.obs.copy()
        transition, done, terminated, ended = venv.step(np.zeros((2, 2)))
        np.testing.assert_array_equal(transition.obs, before)
    assert done.all() and not terminated.any() and not transition.terminated.any()
    assert np.all(ended != 0.0)  # the finished episodes' returns are reported once
    # the stored s' is the last state of the episode, not the first of the next one
    assert not np.allclose(transition.next_obs, venv.obs)
    venv.close()


def test_termination_is_stored_as_terminal():
    venv = HostVectorEnv("gym:BipedalWalker-v3", 2, episode_length=1600, seed=0)
    for _ in range(200):  # a constant splits-like action makes env 0 fall (hull hits the ground)
        transition, done, terminated, _ = venv.step(np.tile([1.0, -1.0, 1.0, -1.0], (2, 1)))
        if terminated.any():
            break
    assert terminated.any()
    np.testing.assert_array_equal(transition.terminated, terminated.astype(np.float32))
    assert transition.reward[terminated][0] == -100.0  # BipedalWalker's fall penalty
    venv.close()


def test_no_recompilation_across_chunks():
    config = make_config({"env": "gym:Swimmer-v5", **TINY})
    traces = TraceCounter()
    trainer = make_train(config, traces)
    carry = trainer.warmup(trainer.init(initial_key(config)))
    chunk = trainer.compile_chunk(carry)
    for _ in range(3):
        carry, metrics = chunk(carry)
    assert int(metrics["env_steps"]) == 200 + 3 * 100
    assert traces["train_chunk"] == 1 and traces["act"] == 1
    assert int(critic_updates(carry.train_state)) == 300  # one update per transition


def test_several_host_envs_and_update_ratio():
    """Two envs stepped in lock-step, one gradient step per vectorised step (update_ratio 0.5)."""
    config = make_config({"env": "gym:Swimmer-v5", **TINY, "num_envs": 2, "update_ratio": 0.5})
    trainer = make_train(config)
    carry = trainer.train_chunk(trainer.warmup(trainer.init(initial_key(config))))[0]
    assert int(carry.env_steps) == 300 and int(carry.buffer.size) == 300
    assert int(critic_updates(carry.train_state)) == 50  # 50 vectorised steps x 1 update
    rows = np.asarray(carry.buffer.data.obs[:300])
    assert not np.allclose(rows[0::2], rows[1::2])  # the two envs are different episodes


def test_resume_restores_learner_and_buffer(tmp_path):
    config = make_config({"env": "gym:Swimmer-v5", **TINY, "output_dir": str(tmp_path),
                          "run_name": "r"})
    run_dir = runner.new_run_dir(config)
    runner.train(config, run_dir, progress=False, max_chunks=2)
    saved = checkpoint.restore(run_dir, make_train(config).init(initial_key(config)), config)
    assert int(saved.env_steps) == 400 and int(saved.buffer.size) == 400
    summary = runner.train(runner.resume_config(run_dir, {}), run_dir, resume=True, progress=False)
    assert summary["finished"] and summary["env_steps"] == 600
    assert [r["env_steps"] for r in read_metrics(run_dir)] == [300, 400, 500, 600]
    with pytest.raises(checkpoint.CheckpointError, match="num_quantiles"):
        runner.resume_config(run_dir, {"num_quantiles": 16})


def test_bad_gym_input_is_refused_before_anything_runs(tmp_path):
    with pytest.raises(ConfigError, match="gym:Nope-v0.*not a registered gymnasium"):
        check_env_name("gym:Nope-v0")
    with pytest.raises(ConfigError, match="not usable.*Box"):
        check_env_name("gym:CartPole-v1")  # discrete actions
    with pytest.raises(ConfigError, match="num_seeds=2 is invalid: must be 1 for a gym"):
        make_config({"env": "gym:Swimmer-v5", "num_seeds": 2})
    assert main(["--env", "gym:Nope-v0", "--output_dir", str(tmp_path)]) == 2
    assert not any(tmp_path.iterdir())  # no run directory was made


def test_presets_follow_table_iii():
    swimmer = make_config({"env": "gym:Swimmer-v5"})
    walker = make_config({"env": "gym:BipedalWalker-v3"})
    assert (swimmer.eta, swimmer.k_start, swimmer.k_end, swimmer.k_decay) == (0.5, 0.1, 0.01, 0.4)
    assert (walker.eta, walker.k_start, walker.k_end, walker.k_decay) == (0.5, 0.1, 0.01, 0.1)
    assert walker.episode_length == 1600 and swimmer.num_envs == 1 and swimmer.update_ratio == 1.0
    assert config_lib.preset_path("gym:HalfCheetah-v5").name == "gym_halfcheetah.yaml"
