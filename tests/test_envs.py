"""Vectorised env: true next observation, truncation vs termination, fresh auto-reset."""


import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kdac_jax.config import ConfigError
from kdac_jax.envs import available_envs, make_env, make_vector_env

from conftest import tiny_config


def test_time_limit_truncates_without_terminal_and_keeps_true_next_obs():
    venv = make_vector_env(tiny_config(episode_length=3, num_envs=2))
    state = venv.reset(jax.random.PRNGKey(0))
    step = jax.jit(venv.step)
    zero = jnp.zeros((2, 2))
    for t in range(3):
        before = state
        state, tr, stats = step(state, zero + 0.5)
    # the third step hit the time limit: not terminal, next_obs is the moved point, not the reset
    np.testing.assert_allclose(tr.next_obs, before.brax_state.obs + 0.05, rtol=1e-6)
    np.testing.assert_array_equal(tr.terminated, [0.0, 0.0])
    assert int(stats.count) == 2
    assert not np.allclose(state.brax_state.obs, tr.next_obs)  # envs were reset afresh
    np.testing.assert_array_equal(state.episode_step, [0, 0])
    np.testing.assert_array_equal(state.episode_return, [0.0, 0.0])


def test_termination_sets_terminal_and_resets_only_that_env():
    venv = make_vector_env(tiny_config(episode_length=1000, num_envs=2))
    state = venv.reset(jax.random.PRNGKey(1))
    # push env 0 out of the box [-2, 2]: it terminates; env 1 stays still
    pos = state.brax_state.pipeline_state.at[0].set(jnp.array([1.99, 0.0]))
    state = state.replace(brax_state=state.brax_state.replace(pipeline_state=pos, obs=pos))
    state, tr, stats = venv.step(state, jnp.array([[1.0, 0.0], [0.0, 0.0]]))
    np.testing.assert_array_equal(tr.terminated, [1.0, 0.0])
    np.testing.assert_allclose(tr.next_obs[0], [2.09, 0.0], rtol=1e-6)
    assert int(stats.count) == 1
    assert float(jnp.max(jnp.abs(state.brax_state.obs[0]))) <= 1.0  # fresh reset in [-1, 1]
    np.testing.assert_allclose(state.brax_state.obs[1], pos[1])
    np.testing.assert_array_equal(state.episode_step, [0, 1])


def test_fresh_resets_differ_between_episodes():
    venv = make_vector_env(tiny_config(episode_length=1, num_envs=4))
    state = venv.reset(jax.random.PRNGKey(2))
    starts = []
    for _ in range(3):
        state, _, _ = venv.step(state, jnp.zeros((4, 2)))
        starts.append(np.asarray(state.brax_state.obs))
    assert not np.allclose(starts[0], starts[1]) and not np.allclose(starts[1], starts[2])


def test_unknown_env_lists_available():
    with pytest.raises(ConfigError, match="available: .*ant.*point_mass"):
        make_env("antt")
    assert {"ant", "halfcheetah", "walker2d", "point_mass"} <= set(available_envs())


def test_a_local_env_run_never_imports_brax():
    """point_mass and cartpole are plain JAX: a run on them starts without brax and MJX (about
    1.5 s of every start), and brax comes in only when a brax env is asked for."""
    import subprocess
    import sys

    code = ("import sys; from kdac_jax import api, config, runner, envs\n"
            "c = config.make_config({'env': 'point_mass'}); envs.check_env_name(c.env)\n"
            "envs.make_vector_env(c).reset(__import__('jax').random.PRNGKey(0))\n"
            "assert 'brax' not in sys.modules and 'mujoco' not in sys.modules, 'imported'\n"
            "envs.make_env('ant'); assert 'brax' in sys.modules\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
