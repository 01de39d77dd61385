"""The critic's split first layer is the Dense layer on concat(s, a): same parameters, same outputs."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from kdac_jax.networks import QuantileCritic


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
