"""The critic's split first layer is the Dense layer on concat(s, a): same parameters, same outputs;
the monotone head; bfloat16 products (`matmul_dtype`)."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kdac_jax.networks import (MONOTONE_STEP_INIT, Actor, CriticEnsemble, GaussianActor,
                               QuantileCritic, monotone_quantiles)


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


def dot_operand_dtypes(fn, *args) -> list:
    """(lhs, rhs, result) dtypes of every dot_general in fn's jaxpr, nested ones included. An
    operand widened from bfloat16 right before the product (`networks.low_precision_product` on
    the CPU) counts as bfloat16: it holds bfloat16 values."""
    found = []

    def walk(jaxpr):
        widened = {eqn.outvars[0]: str(eqn.invars[0].aval.dtype) for eqn in jaxpr.eqns
                   if eqn.primitive.name == "convert_element_type"
                   and str(eqn.invars[0].aval.dtype) == "bfloat16"}
        for eqn in jaxpr.eqns:
            if eqn.primitive.name == "dot_general":
                operands = tuple(widened.get(v, str(v.aval.dtype)) for v in eqn.invars)
                found.append((*operands, str(eqn.outvars[0].aval.dtype)))
            for sub in jax.core.jaxprs_in_params(eqn.params):
                walk(sub)

    walk(jax.make_jaxpr(fn)(*args).jaxpr)
    return found


NETWORKS = {
    "actor": lambda dtype: (Actor(3, (32, 32), matmul_dtype=dtype), False),
    "gaussian_actor": lambda dtype: (GaussianActor(3, (32, 32), matmul_dtype=dtype), False),
    "quantile_critic": lambda dtype: (QuantileCritic(7, (32, 32), matmul_dtype=dtype), True),
    "monotone_critic": lambda dtype: (QuantileCritic(7, (32, 32), monotone=True, matmul_dtype=dtype), True),
    "critic_ensemble": lambda dtype: (CriticEnsemble(3, 5, (32, 32), matmul_dtype=dtype), True),
}


@pytest.mark.parametrize("name", sorted(NETWORKS))
def test_bfloat16_matmuls_round_only_the_products(name):
    """matmul_dtype=bfloat16: every product of the network takes bfloat16 operands and gives a
    float32 result; the parameters are the float32 network's (same tree, dtypes and initial values,
    so a checkpoint serves either); the outputs stay float32 and within bfloat16 rounding of the
    float32 network's, and differ from them (the products were rounded)."""
    obs = jax.random.normal(jax.random.PRNGKey(4), (16, 6))
    action = jax.random.uniform(jax.random.PRNGKey(5), (16, 2), minval=-1, maxval=1)
    (mixed, takes_action), (plain, _) = NETWORKS[name]("bfloat16"), NETWORKS[name]("float32")
    inputs = (obs, action) if takes_action else (obs,)
    params = plain.init(jax.random.PRNGKey(3), *inputs)
    jax.tree.map(np.testing.assert_array_equal, mixed.init(jax.random.PRNGKey(3), *inputs), params)
    assert {x.dtype for x in jax.tree.leaves(params)} == {jnp.dtype("float32")}
    dots = dot_operand_dtypes(lambda p: mixed.apply(p, *inputs), params)
    assert dots and all(d == ("bfloat16", "bfloat16", "float32") for d in dots), dots
    assert all(d == ("float32",) * 3 for d in dot_operand_dtypes(lambda p: plain.apply(p, *inputs), params))
    for out, ref in zip(jax.tree.leaves(mixed.apply(params, *inputs)),
                        jax.tree.leaves(plain.apply(params, *inputs))):
        assert out.dtype == jnp.float32
        error = float(jnp.linalg.norm(out - ref) / jnp.linalg.norm(ref))
        assert 0 < error < 2e-2, error


def test_bfloat16_matmuls_give_float32_gradients_close_to_float32():
    """The gradient of a loss through a bfloat16-product critic takes bfloat16 products backward
    too (the cotangent rounded like the operands), and is float32, parameter by parameter within
    bfloat16 rounding of the float32 critic's."""
    obs = jax.random.normal(jax.random.PRNGKey(4), (64, 6))
    action = jax.random.uniform(jax.random.PRNGKey(5), (64, 2), minval=-1, maxval=1)
    grads = {}
    for dtype in ("float32", "bfloat16"):
        critic = QuantileCritic(7, (32, 32), matmul_dtype=dtype)
        params = critic.init(jax.random.PRNGKey(3), obs, action)
        grad = jax.grad(lambda p: jnp.mean(critic.apply(p, obs, action) ** 2))
        dots = dot_operand_dtypes(grad, params)
        assert len(dots) >= 4 + 6  # forward 4; backward at least each kernel's gradient, 6
        assert all(d == (dtype, dtype, "float32") for d in dots), dots
        grads[dtype] = grad(params)
    for mixed, plain in zip(jax.tree.leaves(grads["bfloat16"]), jax.tree.leaves(grads["float32"])):
        assert mixed.dtype == jnp.float32
        assert float(jnp.linalg.norm(mixed - plain) / jnp.linalg.norm(plain)) < 3e-2
