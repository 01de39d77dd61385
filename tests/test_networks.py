"""The critic's split first layer is the Dense layer on concat(s, a): same parameters, same outputs."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from kdac_jax.networks import MONOTONE_STEP_INIT, QuantileCritic, monotone_quantiles


class ConcatCritic(nn.Module):
    """The textbook critic: Dense layers on concat(s, a)."""

    num_quantiles: int
    hidden: tuple

    @nn.compact
    def __call__(self, obs, action):
        x = jnp.concatenate([obs, action], axis=-1)
        for width in self.hidden:
            x = nn.relu(nn.Dense(width)(x))
        return nn.Dense(self.num_quantiles)(x)


def test_initial_parameters_and_outputs_equal_a_dense_layer_on_the_concatenation():
    obs_size, action_size, hidden, n = 27, 8, (64, 32), 7
    key = jax.random.PRNGKey(3)
    obs = jax.random.normal(jax.random.PRNGKey(4), (5, obs_size))
    action = jax.random.uniform(jax.random.PRNGKey(5), (5, action_size), minval=-1, maxval=1)
    ours, ref = QuantileCritic(n, hidden), ConcatCritic(n, hidden)
    params, ref_params = ours.init(key, obs, action), ref.init(key, obs, action)
    jax.tree.map(np.testing.assert_array_equal, params, ref_params)
    np.testing.assert_allclose(ours.apply(params, obs, action), ref.apply(ref_params, obs, action),
                               rtol=1e-5, atol=1e-6)
    # the action rows are drawn with the concatenated fan-in, not their own (8): same scale as the
    # state rows
    kernel = params["params"]["Dense_0"]["kernel"]
    ratio = float(jnp.var(kernel[obs_size:]) / jnp.var(kernel[:obs_size]))
    assert 0.6 < ratio < 1.6, ratio


def test_one_state_broadcasts_against_many_actions():
    critic = QuantileCritic(4, (16, 16))
    obs = jax.random.normal(jax.random.PRNGKey(0), (3, 5))
    actions = jax.random.normal(jax.random.PRNGKey(1), (3, 6, 2))
    params = critic.init(jax.random.PRNGKey(2), obs, actions[:, 0])
    broadcast = critic.apply(params, obs[:, None], actions)
    looped = jnp.stack([critic.apply(params, obs, actions[:, j]) for j in range(6)], axis=1)
    assert broadcast.shape == (3, 6, 4)
    np.testing.assert_allclose(broadcast, looped, rtol=1e-5, atol=1e-6)


def test_monotone_head_is_ascending_and_starts_narrow():
    """quantile_head=monotone: ascending outputs for any parameters (no sort needed), and at
    initialisation neighbouring quantiles about MONOTONE_STEP_INIT apart rather than O(1)."""
    obs = jax.random.normal(jax.random.PRNGKey(4), (64, 6))
    action = jax.random.uniform(jax.random.PRNGKey(5), (64, 2), minval=-1, maxval=1)
    critic = QuantileCritic(50, (32, 32), monotone=True)
    params = critic.init(jax.random.PRNGKey(3), obs, action)
    q = critic.apply(params, obs, action)
    assert q.shape == (64, 50)
    gaps = np.diff(np.asarray(q), axis=-1)
    assert np.all(gaps >= 0)
    assert 0.2 * MONOTONE_STEP_INIT < float(np.median(gaps)) < 5 * MONOTONE_STEP_INIT
    # far from initialisation (large weights, extreme raw outputs) it still never crosses
    wild = jax.tree.map(lambda x: 30.0 * jax.random.normal(jax.random.PRNGKey(9), x.shape), params)
    assert np.all(np.diff(np.asarray(critic.apply(wild, obs, action)), axis=-1) >= 0)


def test_monotone_quantiles_is_first_output_plus_cumulative_softplus():
    raw = jax.random.normal(jax.random.PRNGKey(0), (3, 7)) * 4.0
    expected = np.asarray(raw[:, :1]) + np.concatenate(
        [np.zeros((3, 1)), np.cumsum(np.log1p(np.exp(np.asarray(raw[:, 1:], np.float64))), axis=-1)],
        axis=-1)
    np.testing.assert_allclose(monotone_quantiles(raw), expected, rtol=1e-5, atol=1e-5)
