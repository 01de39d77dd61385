"""The baselines through the whole trainer: each learns the cheap tasks with a margin over random
actions, and its point_mass run (two seeds) checkpoints, resumes exactly, restores its policy and
evaluates, with the same code as KDAC."""

import jax
import numpy as np
import pytest

from kdac_jax import checkpoint, evaluate, runner
from kdac_jax.config import ALGORITHMS, foreign_fields, make_config
from kdac_jax.metrics_log import read_metrics
from kdac_jax.trainer import initial_key, make_train

from conftest import tiny
from test_trainer import random_policy_return

BASELINES = tuple(name for name in ALGORITHMS if name != "kdac")  # every registered baseline
CARTPOLE_SETTINGS = {"sdpg": dict(critic_layer_norm=True)}
"""SDPG's actor saturates the wrong way on cartpole at these sizes with a plain critic (9.1 at 4k to
24k steps, also with 32 samples, actor_lr 1e-4, noise 0.3 or seed 1); with a layer-normalised
critic it scored 106.9, 200.0 and 68.2 at 12k on seeds 0, 1 and 2 (this test runs seed 0)."""
TIMING_KEYS = ("training/sps", "training/updates_per_s", "training/compile_s", "wall_s")
LEARNING = dict(num_envs=8, warmup_steps=1000, batch_size=64, actor_hidden=(64, 64),
                critic_hidden=(64, 64), num_quantiles=8, update_ratio=0.5, log_every=1000,
                eval_episodes=16)


def learning_config(algorithm, **overrides):
    sizes = {k: v for k, v in LEARNING.items() if k not in foreign_fields(algorithm)}
    return make_config({"algorithm": algorithm, **sizes, **overrides})


@pytest.mark.parametrize("algorithm", BASELINES)
def test_learns_point_mass_with_two_seeds_and_resumes_exactly(algorithm, tmp_path):
    """At the suite's tiny sizes with two seeds: the programs of its sweep test of the algorithm
    (tests/test_sweep.py), two agents at the same sizes, so that they are compiled once."""
    def run(name, total_steps, stop_after=None):
        config = make_config(tiny({"algorithm": algorithm, "total_steps": total_steps,
                                   "num_seeds": 2, "eval_every": 2000, "checkpoint_every": 2000,
                                   "keep_checkpoints": 10, "output_dir": str(tmp_path),
                                   "run_name": name}))
        run_dir = runner.new_run_dir(config)
        runner.train(config, run_dir, progress=False, max_chunks=stop_after)
        if stop_after:
            runner.train(config, run_dir, resume=True, progress=False)
        return config, run_dir

    # both seeds of every baseline score 43-47 of at most 50 at 10k steps (27-29 at 7k for TQC)
    config, full = run("full", 10_000)
    records = read_metrics(full)
    random_return = random_policy_return(config)
    # both seeds learn (KDAC's test asks the same margin at 8k steps)
    for seed in (0, 1):
        assert records[-1][f"eval/episode_return/seed_{seed}"] > random_return + 20.0, records[-1]
    assert "eval/q_bias" in records[-1]  # null here: no point_mass episode ends early
    # a run stopped after its first logged chunk and resumed is the full run up to its end (a
    # baseline's steps do not depend on total_steps): the state and the logs, bit for bit
    short_config, short = run("short", 4000, stop_after=1)
    template = make_train(config).init(initial_key(config))
    at_4000 = checkpoint.restore(full, template, config, step=4000)
    resumed = checkpoint.restore(short, template, short_config)
    assert all(jax.tree.leaves(jax.tree.map(lambda x, y: bool(np.array_equal(x, y)), at_4000,
                                            resumed)))
    strip = lambda rs: [{k: v for k, v in r.items() if k not in TIMING_KEYS} for r in rs]
    assert strip(read_metrics(short)) == strip([r for r in records if r["env_steps"] <= 4000])
    # the policy alone, as a notebook restores it, acts as the trained learner's policy
    policy, _ = checkpoint.load_policy(full, seed_index=1)
    final = checkpoint.restore(full, template, config)
    obs = jax.random.normal(jax.random.PRNGKey(1), (5, 2))
    seed_1 = jax.tree.map(lambda x: x[1], final.train_state.actor_params)
    np.testing.assert_allclose(policy(obs), make_train(config).learner.policy(seed_1, obs), rtol=1e-6)
    # python -m kdac_jax.evaluate repeats the logged final evaluation
    scored = evaluate.score(full)
    assert scored["agents"][1]["eval/episode_return"] == pytest.approx(
        records[-1]["eval/episode_return/seed_1"], rel=1e-5)


@pytest.mark.parametrize("algorithm", BASELINES)
def test_learns_to_balance_cartpole(algorithm):
    config = learning_config(algorithm, env="cartpole", total_steps=12_000, buffer_size=12_000,
                             episode_length=200, **CARTPOLE_SETTINGS.get(algorithm, {}))
    trainer = make_train(config)
    carry = trainer.warmup(trainer.init(initial_key(config)))
    lengths = config.chunk_lengths(int(carry.env_steps))
    assert set(lengths) == {config.chunk_env_steps}  # whole chunks: one program
    for _ in lengths:
        carry, _ = trainer.train_chunk(carry)
    result = trainer.evaluate(carry, jax.random.PRNGKey(9))
    random_return = random_policy_return(config)
    assert 15.0 < random_return < 45.0, random_return
    assert float(result["eval/episode_return"]) > random_return + 50.0, (result, random_return)
