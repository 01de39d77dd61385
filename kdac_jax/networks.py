"""Flax actor pi(s; phi) and quantile critic theta(s, a; psi) (paper Section III-B, Table II)."""

from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np


def hidden_activation(x, layer_norm: bool, name: str):
    """ReLU, after a LayerNorm when `layer_norm` is set (a deviation from the paper, off by default)."""
    return nn.relu(nn.LayerNorm(name=name)(x) if layer_norm else x)


def mlp_trunk(x, hidden: Sequence[int], layer_norm: bool):
    """The hidden layers of an actor, Dense_i then ReLU (after norm_i with `layer_norm`), built
    inside the calling module's compact method."""
    for i, width in enumerate(hidden):
        x = hidden_activation(nn.Dense(width, name=f"Dense_{i}")(x), layer_norm, f"norm_{i}")
    return x


class Actor(nn.Module):
    """Deterministic policy: MLP with ReLU, tanh output in [-1, 1]."""

    action_size: int
    hidden: Sequence[int] = (256, 256)
    layer_norm: bool = False

    @nn.compact
    def __call__(self, obs):
        x = mlp_trunk(obs, self.hidden, self.layer_norm)
        return jnp.tanh(nn.Dense(self.action_size, name=f"Dense_{len(self.hidden)}")(x))


class StateActionDense(nn.Module):
    """A Dense layer on concat(s, a), applied as s @ W[:O] + a @ W[O:] + b.

    W is one lecun_normal matrix over the concatenated fan-in O + A (what `nn.Dense` on the
    concatenation draws, under the same name and key), so parameters and initial outputs are
    those of the concatenated layer; only the application is split, so that `obs` [..., 1, O]
    broadcasts against `action` [..., n, A] and the state half is computed once per state rather
    than once per Monte-Carlo action.
    """

    features: int

    @nn.compact
    def __call__(self, obs, action):
        obs_size = obs.shape[-1]
        kernel = self.param("kernel", nn.initializers.lecun_normal(),
                            (obs_size + action.shape[-1], self.features), jnp.float32)
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,), jnp.float32)
        kernel, bias = kernel.astype(obs.dtype), bias.astype(obs.dtype)
        return obs @ kernel[:obs_size] + action @ kernel[obs_size:] + bias


MONOTONE_STEP_INIT = 0.01
"""Initial gap between neighbouring quantiles of the monotone head (its increments' bias is
softplus^-1 of this), so that N = 200 quantiles start spread over about 2 rather than about 140."""


def monotone_quantiles(raw):
    """[..., N] unconstrained outputs -> [..., N] ascending quantiles, non-crossing by construction.

    theta_1 = raw_1, theta_i = raw_1 + sum_{j=2..i} softplus(raw_j). Every increment is >= 0 in
    floating point too, so the result is exactly what sorting it would give.
    """
    steps = jax.nn.softplus(raw[..., 1:])
    return jnp.concatenate([raw[..., :1], raw[..., :1] + jnp.cumsum(steps, axis=-1)], axis=-1)


class QuantileCritic(nn.Module):
    """N quantile locations of Z(s, a): MLP on concat(s, a) with ReLU (first layer: StateActionDense).

    `monotone` makes the outputs ascending by construction (`monotone_quantiles`); otherwise they are
    unconstrained and the losses sort them, as in the paper.
    """

    num_quantiles: int
    hidden: Sequence[int] = (256, 256)
    layer_norm: bool = False
    monotone: bool = False

    @nn.compact
    def __call__(self, obs, action):
        x = hidden_activation(StateActionDense(self.hidden[0], name="Dense_0")(obs, action),
                              self.layer_norm, "norm_0")
        for i, width in enumerate(self.hidden[1:], start=1):
            x = hidden_activation(nn.Dense(width, name=f"Dense_{i}")(x), self.layer_norm, f"norm_{i}")
        if not self.monotone:
            return nn.Dense(self.num_quantiles, name=f"Dense_{len(self.hidden)}")(x)
        step_bias = float(np.log(np.expm1(MONOTONE_STEP_INIT)))
        bias_init = lambda key, shape, dtype: jnp.full(shape, step_bias, dtype).at[0].set(0.0)
        raw = nn.Dense(self.num_quantiles, bias_init=bias_init, name=f"Dense_{len(self.hidden)}")(x)
        return monotone_quantiles(raw)


class CriticEnsemble(nn.Module):
    """`num_critics` independent critics of `num_outputs` values each (one Q value for TD3 and SAC,
    N quantile locations for TQC), stacked on a leading axis: (obs, action) -> [C, ..., outputs].
    Each member is a `QuantileCritic` with its own initialisation."""

    num_critics: int
    num_outputs: int
    hidden: Sequence[int] = (256, 256)
    layer_norm: bool = False

    @nn.compact
    def __call__(self, obs, action):
        stacked = nn.vmap(QuantileCritic, variable_axes={"params": 0}, split_rngs={"params": True},
                          in_axes=None, out_axes=0, axis_size=self.num_critics)
        return stacked(self.num_outputs, tuple(self.hidden), self.layer_norm, name="critics")(obs, action)


LOG_STD_BOUNDS = (-20.0, 2.0)
"""Bounds of the Gaussian actor's log standard deviation (those of SAC's reference code)."""


class GaussianActor(Actor):
    """SAC's policy, with the `Actor`'s fields and hidden layers: the mean and log standard
    deviation of a Gaussian over pre-tanh actions; `sample_squashed` draws tanh-squashed actions
    and their log-probabilities."""

    @nn.compact
    def __call__(self, obs):
        x = mlp_trunk(obs, self.hidden, self.layer_norm)
        mean = nn.Dense(self.action_size, name="mean")(x)
        log_std = jnp.clip(nn.Dense(self.action_size, name="log_std")(x), *LOG_STD_BOUNDS)
        return mean, log_std


def sample_squashed(mean, log_std, key):
    """a = tanh(u), u ~ N(mean, exp(log_std)^2), and log pi(a) = log N(u) - sum log(1 - tanh(u)^2)
    (SAC, Haarnoja et al. 2018, appendix C), the correction in the stable form
    2 (log 2 - u - softplus(-2u)). [..., A] -> ([..., A], [...])."""
    u = mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape)
    gaussian = -0.5 * ((u - mean) / jnp.exp(log_std)) ** 2 - log_std - 0.5 * jnp.log(2 * jnp.pi)
    correction = 2.0 * (jnp.log(2.0) - u - jax.nn.softplus(-2.0 * u))
    return jnp.tanh(u), jnp.sum(gaussian - correction, axis=-1)
