"""The baselines through the whole trainer: they learn the cheap tasks with a margin over random
actions, and a run of each checkpoints, resumes exactly, trains several seeds, restores its policy
and evaluates, with the same code as KDAC."""

import jax
import numpy as np
import pytest

from kdac_jax import checkpoint, evaluate, runner
from kdac_jax.config import make_config
from kdac_jax.metrics_log import read_metrics
from kdac_jax.trainer import initial_key, make_train

from conftest import TINY
from test_trainer import random_policy_return

BASELINES = ("ddpg", "td3", "sac", "tqc")
TIMING_KEYS = ("training/sps", "training/updates_per_s", "training/compile_s", "wall_s")
LEARNING = dict(num_envs=8, warmup_steps=1000, batch_size=64, actor_hidden=(64, 64),
                critic_hidden=(64, 64), num_quantiles=16, update_ratio=0.5, log_every=1000,
                eval_episodes=16)


def learned_return(config) -> float:
    trainer = make_train(config)
    carry = trainer.warmup(trainer.init(initial_key(config)))
    lengths = config.chunk_lengths(int(carry.env_steps))
    assert set(lengths) == {config.chunk_env_steps}  # whole chunks: one program
    for _ in lengths:
        carry, _ = trainer.train_chunk(carry)
    return float(trainer.evaluate(carry, jax.random.PRNGKey(9))["eval/episode_return"])


@pytest.mark.parametrize("algorithm", BASELINES)
def test_learns_point_mass_far_above_random(algorithm):
    config = make_config({"env": "point_mass", "algorithm": algorithm, "total_steps": 10_000,
                          "buffer_size": 10_000, **LEARNING})
    random_return = random_policy_return(config)
    # KDAC's test asks the same margin at 12k steps; trained policies score about 45 of 50
    assert learned_return(config) > random_return + 20.0, random_return


@pytest.mark.parametrize("algorithm", BASELINES)
def test_learns_to_balance_cartpole(algorithm):
    config = make_config({"env": "cartpole", "algorithm": algorithm, "total_steps": 15_000,
                          "buffer_size": 15_000, "episode_length": 200, **LEARNING})
    random_return = random_policy_return(config)
    assert 15.0 < random_return < 45.0, random_return
    assert learned_return(config) > random_return + 50.0, random_return


@pytest.mark.parametrize("algorithm", BASELINES)
def test_a_baseline_run_resumes_exactly_with_seeds_and_restores_its_policy(algorithm, tmp_path):
    def fresh(name):
        config = make_config({**TINY, "algorithm": algorithm, "num_seeds": 2, "total_steps": 1200,
                              "checkpoint_every": 400, "output_dir": str(tmp_path), "run_name": name})
        return config, runner.new_run_dir(config)

    config_a, dir_a = fresh("a")
    runner.train(config_a, dir_a, progress=False)
    config_b, dir_b = fresh("b")
    runner.train(config_b, dir_b, progress=False, max_chunks=2)
    runner.train(config_b, dir_b, resume=True, progress=False)
    template = make_train(config_a).init(initial_key(config_a))
    final_a = checkpoint.restore(dir_a, template, config_a)
    final_b = checkpoint.restore(dir_b, template, config_b)
    assert all(jax.tree.leaves(jax.tree.map(lambda x, y: bool(np.array_equal(x, y)), final_a, final_b)))
    strip = lambda records: [{k: v for k, v in r.items() if k not in TIMING_KEYS} for r in records]
    records = read_metrics(dir_a)
    assert strip(records) == strip(read_metrics(dir_b))
    # each seed's evaluation, and the Q-bias record (null here: no point_mass episode ends early)
    assert "eval/episode_return/seed_1" in records[-1] and "eval/q_bias" in records[-1]
    # the policy alone, as a notebook restores it, acts as the trained learner's policy
    policy, _ = checkpoint.load_policy(dir_a, seed_index=1)
    obs = jax.random.normal(jax.random.PRNGKey(1), (5, 2))
    learner = make_train(config_a).learner
    seed_1 = jax.tree.map(lambda x: x[1], final_a.train_state.actor_params)
    np.testing.assert_allclose(policy(obs), learner.policy(seed_1, obs), rtol=1e-6)
    # python -m kdac_jax.evaluate repeats the logged final evaluation
    scored = evaluate.score(dir_a)
    logged = records[-1]["eval/episode_return/seed_0"]
    assert scored["agents"][0]["eval/episode_return"] == pytest.approx(logged, rel=1e-5)
