"""Flax actor pi(s; phi) and quantile critic theta(s, a; psi) (paper Section III-B, Table II)."""

from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp


class Actor(nn.Module):
    """Deterministic policy: MLP with ReLU, tanh output in [-1, 1]."""

    action_size: int
    hidden: Sequence[int] = (256, 256)

    @nn.compact
    def __call__(self, obs):
        x = obs
        for width in self.hidden:
            x = nn.relu(nn.Dense(width)(x))
        return jnp.tanh(nn.Dense(self.action_size)(x))


class QuantileCritic(nn.Module):
    """N quantile locations of Z(s, a): MLP on concat(s, a) with ReLU.

    The first layer is written as W_s s + W_a a + b, which equals a Dense layer on concat(s, a), so
    `obs` [..., 1, O] broadcasts against `action` [..., n, A]: the state half of the first layer is
    computed once per state rather than once per Monte-Carlo action.
    """

    num_quantiles: int
    hidden: Sequence[int] = (256, 256)

    @nn.compact
    def __call__(self, obs, action):
        x = nn.Dense(self.hidden[0], name="obs_in")(obs) + nn.Dense(
            self.hidden[0], use_bias=False, name="action_in")(action)
        x = nn.relu(x)
        for width in self.hidden[1:]:
            x = nn.relu(nn.Dense(width)(x))
        return nn.Dense(self.num_quantiles)(x)


def make_networks(config, action_size: int):
    """Actor and critic modules sized from the config."""
    return (Actor(action_size, tuple(config.actor_hidden)),
            QuantileCritic(config.num_quantiles, tuple(config.critic_hidden)))


def init_params(actor: Actor, critic: QuantileCritic, key, obs_size: int, action_size: int):
    actor_key, critic_key = jax.random.split(key)
    obs, action = jnp.zeros((1, obs_size)), jnp.zeros((1, action_size))
    return actor.init(actor_key, obs), critic.init(critic_key, obs, action)
