"""One short real-MJX run per paper environment: few envs, few steps, tiny nets; shapes and finite metrics.

Each compile of the MJX step costs 10-40 s of CPU, so only the programs that put the env's step to
a new use are compiled here: the reset (init) and the training chunk, which must train from the
freshly reset carry without a second trace (the stepped state keeps reset's types). The warmup and
the evaluation rollout run the same vectorised step in the same code for every env; they are
tested on the local envs (tests/test_trainer.py, tests/test_evaluation.py), the rollout on MJX ant
by the notebook test.
"""

import jax
import numpy as np
import pytest

from kdac_jax import checkpoint
from kdac_jax.trainer import make_train

from conftest import TraceCounter, tiny_config

SIZES = {"ant": (27, 8), "halfcheetah": (17, 6), "walker2d": (17, 6)}


@pytest.mark.parametrize("env", sorted(SIZES))
def test_mjx_env_trains_and_checkpoints(env, tmp_path):
    config = tiny_config(env=env, backend="mjx", num_envs=2, total_steps=100, warmup_steps=40,
                         batch_size=16, episode_length=30, actor_hidden=(16,), critic_hidden=(16,),
                         num_quantiles=4, mc_samples=2, update_ratio=0.5, log_every=20,
                         eval_episodes=2, buffer_size=100)
    traces = TraceCounter()
    trainer = make_train(config, traces)
    obs_size, action_size = SIZES[env]
    assert (trainer.venv.obs_size, trainer.venv.action_size) == (obs_size, action_size)
    carry = trainer.init(jax.random.PRNGKey(0))
    assert carry.buffer.data.obs.shape == (100, obs_size)
    assert carry.buffer.data.action.shape == (100, action_size)
    for _ in range(3):
        carry, metrics = trainer.train_chunk(carry)
    assert int(metrics["env_steps"]) == 3 * 20 == int(carry.buffer.size)
    for key in ("training/critic_loss", "training/actor_loss", "training/q_clip"):
        assert np.isfinite(float(metrics[key])), key
    assert traces["train_chunk"] == 1
    stored = np.asarray(carry.buffer.data.next_obs[: int(carry.buffer.size)])
    assert np.all(np.isfinite(stored))
    # the MJX state (with its zero-size arrays) survives a checkpoint round trip
    saver = checkpoint.Checkpointer(tmp_path, config)
    saver.save(carry)
    saver.close()
    restored = checkpoint.restore(tmp_path, trainer.init(jax.random.PRNGKey(5)), config)
    same = jax.tree.map(lambda a, b: bool(np.array_equal(a, b)), restored, carry)
    assert all(jax.tree.leaves(same))
