"""Flax actor pi(s; phi) and quantile critic theta(s, a; psi) (paper Section III-B, Table II)."""

import functools
from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np


def mixed_dot_general(matmul_dtype: str):
    """The `dot_general` of every Dense layer: float32 as is (None: flax's `lax.dot_general`), or
    `mixed_matmul` in `matmul_dtype` (mixed precision as FastTD3 ships it)."""
    if matmul_dtype == "float32":
        return None
    dtype = jnp.dtype(matmul_dtype)

    def dot_general(lhs, rhs, dimension_numbers, precision=None, preferred_element_type=None):
        if dimension_numbers != (((lhs.ndim - 1,), (0,)), ((), ())) or rhs.ndim != 2:
            raise ValueError(f"mixed precision covers x [..., I] @ W [I, O] only, not {dimension_numbers}")
        return mixed_matmul(lhs, rhs, dtype)

    return dot_general


def low_precision_product(lhs, rhs, dimension_numbers):
    """lax.dot_general of two low-precision (bfloat16) operands, accumulated and returned in
    float32. XLA's CPU runtime has no bfloat16 x bfloat16 = float32 product for batched operands
    (critic ensembles, vmapped seeds), so on the CPU the operands are widened first: the same
    products (the product of two bfloat16 values is exact in float32), summed in float32 as on a
    GPU. Elsewhere the product takes the bfloat16 operands themselves (tensor cores)."""
    if jax.default_backend() == "cpu":
        lhs, rhs = lhs.astype(jnp.float32), rhs.astype(jnp.float32)
    return jax.lax.dot_general(lhs, rhs, dimension_numbers, preferred_element_type=jnp.float32)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2,))
def mixed_matmul(x, kernel, dtype):
    """x [..., I] @ kernel [I, O] with both operands rounded to `dtype` (bfloat16) and the product
    accumulated and returned in float32; the backward products take `dtype` operands too (the
    cotangent rounded like the forward operands) and return float32 gradients. Parameters,
    activations, norms and losses stay float32: only the products' inputs are rounded."""
    return _mixed_matmul_fwd(x, kernel, dtype)[0]


def _mixed_matmul_fwd(x, kernel, dtype):
    x_low, kernel_low = x.astype(dtype), kernel.astype(dtype)
    out = low_precision_product(x_low, kernel_low, (((x.ndim - 1,), (0,)), ((), ())))
    # zero-size stand-ins carry the operands' own dtypes, which their gradients must have
    return out, (x_low, kernel_low, jnp.zeros(0, x.dtype), jnp.zeros(0, kernel.dtype))


def _mixed_matmul_bwd(dtype, residuals, grad):
    x_low, kernel_low, x_like, kernel_like = residuals
    grad_low = grad.astype(dtype)
    grad_x = low_precision_product(grad_low, kernel_low, (((grad.ndim - 1,), (1,)), ((), ())))
    rows = lambda a: a.reshape(-1, a.shape[-1])
    grad_kernel = low_precision_product(rows(x_low), rows(grad_low), (((0,), (0,)), ((), ())))
    return grad_x.astype(x_like.dtype), grad_kernel.astype(kernel_like.dtype)


mixed_matmul.defvjp(_mixed_matmul_fwd, _mixed_matmul_bwd)


def matmul(x, kernel, matmul_dtype: str):
    """x [..., I] @ kernel [I, O] in `matmul_dtype` (`mixed_matmul`; float32: a plain product)."""
    if matmul_dtype == "float32":
        return x @ kernel
    return mixed_matmul(x, kernel, jnp.dtype(matmul_dtype))


def dense(features: int, name: str, matmul_dtype: str, **kwargs) -> nn.Dense:
    """nn.Dense whose product takes `matmul_dtype` (`mixed_dot_general`)."""
    return nn.Dense(features, name=name, dot_general=mixed_dot_general(matmul_dtype), **kwargs)


def hidden_activation(x, layer_norm: bool, name: str):
    """ReLU, after a LayerNorm when `layer_norm` is set (a deviation from the paper, off by default)."""
    return nn.relu(nn.LayerNorm(name=name)(x) if layer_norm else x)


def mlp_trunk(x, hidden: Sequence[int], layer_norm: bool, matmul_dtype: str = "float32"):
    """The hidden layers of an actor, Dense_i then ReLU (after norm_i with `layer_norm`), built
    inside the calling module's compact method."""
    for i, width in enumerate(hidden):
        x = hidden_activation(dense(width, f"Dense_{i}", matmul_dtype)(x), layer_norm, f"norm_{i}")
    return x


class Actor(nn.Module):
    """Deterministic policy: MLP with ReLU, tanh output in [-1, 1]."""

    action_size: int
    hidden: Sequence[int] = (256, 256)
    layer_norm: bool = False
    matmul_dtype: str = "float32"

    @nn.compact
    def __call__(self, obs):
        x = mlp_trunk(obs, self.hidden, self.layer_norm, self.matmul_dtype)
        return jnp.tanh(dense(self.action_size, f"Dense_{len(self.hidden)}", self.matmul_dtype)(x))


class StateActionDense(nn.Module):
    """A Dense layer on concat(s, a), applied as s @ W[:O] + a @ W[O:] + b.

    W is one lecun_normal matrix over the concatenated fan-in O + A (what `nn.Dense` on the
    concatenation draws, under the same name and key), so parameters and initial outputs are
    those of the concatenated layer; only the application is split, so that `obs` [..., 1, O]
    broadcasts against `action` [..., n, A] and the state half is computed once per state rather
    than once per Monte-Carlo action.
    """

    features: int
    matmul_dtype: str = "float32"

    @nn.compact
    def __call__(self, obs, action):
        obs_size = obs.shape[-1]
        kernel = self.param("kernel", nn.initializers.lecun_normal(),
                            (obs_size + action.shape[-1], self.features), jnp.float32)
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,), jnp.float32)
        kernel, bias = kernel.astype(obs.dtype), bias.astype(obs.dtype)
        return (matmul(obs, kernel[:obs_size], self.matmul_dtype)
                + matmul(action, kernel[obs_size:], self.matmul_dtype) + bias)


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
    matmul_dtype: str = "float32"

    @nn.compact
    def __call__(self, obs, action):
        first = StateActionDense(self.hidden[0], self.matmul_dtype, name="Dense_0")
        x = hidden_activation(first(obs, action), self.layer_norm, "norm_0")
        for i, width in enumerate(self.hidden[1:], start=1):
            x = hidden_activation(dense(width, f"Dense_{i}", self.matmul_dtype)(x), self.layer_norm,
                                  f"norm_{i}")
        head = f"Dense_{len(self.hidden)}"
        if not self.monotone:
            return dense(self.num_quantiles, head, self.matmul_dtype)(x)
        step_bias = float(np.log(np.expm1(MONOTONE_STEP_INIT)))
        bias_init = lambda key, shape, dtype: jnp.full(shape, step_bias, dtype).at[0].set(0.0)
        raw = dense(self.num_quantiles, head, self.matmul_dtype, bias_init=bias_init)(x)
        return monotone_quantiles(raw)


class CriticEnsemble(nn.Module):
    """`num_critics` independent critics of `num_outputs` values each (one Q value for TD3 and SAC,
    N quantile locations for TQC), stacked on a leading axis: (obs, action) -> [C, ..., outputs].
    Each member is a `QuantileCritic` with its own initialisation."""

    num_critics: int
    num_outputs: int
    hidden: Sequence[int] = (256, 256)
    layer_norm: bool = False
    matmul_dtype: str = "float32"

    @nn.compact
    def __call__(self, obs, action):
        stacked = nn.vmap(QuantileCritic, variable_axes={"params": 0}, split_rngs={"params": True},
                          in_axes=None, out_axes=0, axis_size=self.num_critics)
        return stacked(self.num_outputs, tuple(self.hidden), self.layer_norm,
                       matmul_dtype=self.matmul_dtype, name="critics")(obs, action)


LOG_STD_BOUNDS = (-20.0, 2.0)
"""Bounds of the Gaussian actor's log standard deviation (those of SAC's reference code)."""


class GaussianActor(Actor):
    """SAC's policy, with the `Actor`'s fields and hidden layers: the mean and log standard
    deviation of a Gaussian over pre-tanh actions; `sample_squashed` draws tanh-squashed actions
    and their log-probabilities."""

    @nn.compact
    def __call__(self, obs):
        x = mlp_trunk(obs, self.hidden, self.layer_norm, self.matmul_dtype)
        mean = dense(self.action_size, "mean", self.matmul_dtype)(x)
        log_std = jnp.clip(dense(self.action_size, "log_std", self.matmul_dtype)(x), *LOG_STD_BOUNDS)
        return mean, log_std


def sample_squashed(mean, log_std, key):
    """a = tanh(u), u ~ N(mean, exp(log_std)^2), and log pi(a) = log N(u) - sum log(1 - tanh(u)^2)
    (SAC, Haarnoja et al. 2018, appendix C), the correction in the stable form
    2 (log 2 - u - softplus(-2u)). [..., A] -> ([..., A], [...])."""
    u = mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape)
    gaussian = -0.5 * ((u - mean) / jnp.exp(log_std)) ** 2 - log_std - 0.5 * jnp.log(2 * jnp.pi)
    correction = 2.0 * (jnp.log(2.0) - u - jax.nn.softplus(-2.0 * u))
    return jnp.tanh(u), jnp.sum(gaussian - correction, axis=-1)
