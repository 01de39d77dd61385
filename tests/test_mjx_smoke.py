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

SIZES = {"ant": (27, 8), "halfcheetah": (17, 6), "walker2d": (17, 6)}
ENVS = [pytest.param("ant", marks=pytest.mark.xdist_group("mjx_ant")), "halfcheetah", "walker2d"]
"""Ant's run is the notebook's MuJoCo test's checkpoint too (tests/test_notebooks.py): one worker."""


@pytest.mark.parametrize("env", ENVS)
def test_mjx_env_trains_and_checkpoints(env, mjx_run):
    run = mjx_run(env)
    obs_size, action_size = SIZES[env]
    assert (run.trainer.venv.obs_size, run.trainer.venv.action_size) == (obs_size, action_size)
    assert run.carry.buffer.data.obs.shape == (100, obs_size)
    assert run.carry.buffer.data.action.shape == (100, action_size)
    assert int(run.metrics["env_steps"]) == 3 * 20 == int(run.carry.buffer.size)
    for key in ("training/critic_loss", "training/actor_loss", "training/q_clip"):
        assert np.isfinite(float(run.metrics[key])), key
    assert run.traces["train_chunk"] == 1  # three chunks from the reset's carry, one trace
    stored = np.asarray(run.carry.buffer.data.next_obs[: int(run.carry.buffer.size)])
    assert np.all(np.isfinite(stored))
    # the MJX state (with its zero-size arrays) survives the run's checkpoint round trip
    restored = checkpoint.restore(run.run_dir, run.trainer.init(jax.random.PRNGKey(5)), run.config)
    same = jax.tree.map(lambda a, b: bool(np.array_equal(a, b)), restored, run.carry)
    assert all(jax.tree.leaves(same))
