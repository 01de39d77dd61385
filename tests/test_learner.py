"""The KDAC update: Monte-Carlo target, gradient flow, learning on a fixed batch."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from kdac_jax import losses
from kdac_jax.agent import member_hyperparams
from kdac_jax.algorithms.kdac import make_kdac as make_learner, sample_mc_actions

from conftest import critic_updates, np_target, random_transitions, tiny_config

OBS, ACT, B = 5, 3, 16


def make_batch(key):
    return random_transitions(key, B, OBS, ACT)


def tree_all(pred, tree):
    return all(bool(pred(x)) for x in jax.tree.leaves(tree))


@pytest.fixture
def setup():
    config = tiny_config(num_quantiles=8, mc_samples=4)
    learner = make_learner(config, OBS, ACT)
    state = learner.init(jax.random.PRNGKey(0), member_hyperparams(config))
    # make the target networks differ from the online ones, as they do after training starts
    state = state.replace(
        target_critic_params=jax.tree.map(lambda x: x * 0.9, state.critic_params),
        target_actor_params=jax.tree.map(lambda x: x * 1.1, state.actor_params))
    return config, learner, state, make_batch(jax.random.PRNGKey(1))


def test_mc_actions_shape_noise_and_clip():
    a = jnp.zeros((4, 2))
    s = sample_mc_actions(jax.random.PRNGKey(0), a, 5000, 0.0, 0.1, True)
    assert s.shape == (4, 5000, 2)
    np.testing.assert_allclose(np.std(s), 0.1, rtol=0.05)
    np.testing.assert_allclose(np.mean(s), 0.0, atol=0.01)
    edge = sample_mc_actions(jax.random.PRNGKey(0), jnp.ones((4, 2)), 100, 0.0, 0.5, True)
    assert float(edge.max()) == 1.0
    unclipped = sample_mc_actions(jax.random.PRNGKey(0), jnp.ones((4, 2)), 100, 0.0, 0.5, False)
    assert float(unclipped.max()) > 1.0


def test_bellman_target_equals_per_sample_loop(setup):
    """The vmapped Monte-Carlo target equals eq. 25 built from one critic call per sampled action."""
    config, learner, state, batch = setup
    actor, critic = learner.policy.module, learner.critic
    key = jax.random.PRNGKey(3)
    got = learner.bellman_target(state.target_actor_params, state.target_critic_params, batch, key,
                                 member_hyperparams(config))

    key_s, key_next = jax.random.split(key)
    mc = dict(num_samples=config.mc_samples, mean=config.mc_noise_mean, std=config.mc_noise_std,
              clip=True)
    a_mc = sample_mc_actions(key_s, batch.action, **mc)
    next_action = actor.apply(state.target_actor_params, batch.next_obs)
    a_next_mc = sample_mc_actions(key_next, next_action, **mc)
    q = lambda o, a: np.asarray(critic.apply(state.target_critic_params, o, a))
    q_s_mc = np.stack([q(batch.obs, a_mc[:, j]) for j in range(config.mc_samples)], 1)
    q_next_mc = np.stack([q(batch.next_obs, a_next_mc[:, j]) for j in range(config.mc_samples)], 1)
    discount = config.discount * (1 - np.asarray(batch.terminated))
    want = np_target(q(batch.obs, batch.action), q_s_mc, q_next_mc,
                                 np.asarray(batch.reward), discount, config.eta)
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5)


def test_no_kl_ablation_target(setup):
    config, _, state, batch = setup
    learner = make_learner(dataclasses.replace(config, kl_regularization=False), OBS, ACT)
    actor, critic = learner.policy.module, learner.critic
    got = learner.bellman_target(state.target_actor_params, state.target_critic_params, batch,
                                 jax.random.PRNGKey(0), member_hyperparams(config))
    q_next = critic.apply(state.target_critic_params, batch.next_obs,
                          actor.apply(state.target_actor_params, batch.next_obs))
    want = losses.distributional_td_target(q_next, batch.reward,
                                           config.discount * (1 - batch.terminated))
    np.testing.assert_allclose(got, want, rtol=1e-6)


def test_critic_gradient_only_through_current_critic(setup):
    config, learner, state, batch = setup
    grads = jax.grad(lambda c, ta, tc: learner.critic_loss(c, ta, tc, batch, jax.random.PRNGKey(0),
                                                           1, member_hyperparams(config))[0], argnums=(0, 1, 2))(
        state.critic_params, state.target_actor_params, state.target_critic_params)
    g_critic, g_target_actor, g_target_critic = grads
    assert tree_all(lambda g: jnp.all(g == 0), g_target_actor)
    assert tree_all(lambda g: jnp.all(g == 0), g_target_critic)
    assert any(bool(jnp.any(g != 0)) for g in jax.tree.leaves(g_critic))


def test_actor_gradient_only_through_actor(setup):
    config, learner, state, batch = setup
    g_actor, g_critic = jax.grad(learner.actor_loss, argnums=(0, 1), has_aux=True)(
        state.actor_params, state.critic_params, batch.obs, 1)[0]
    assert all(bool(jnp.any(g != 0)) for g in jax.tree.leaves(g_actor))

    # The update leaves the critic exactly where the critic step alone puts it: the actor loss
    # never moves psi, and the actor step uses the already updated critic.
    key = jax.random.PRNGKey(5)
    new_state, _ = jax.jit(learner.step)(state, batch, key, 1, member_hyperparams(config))
    c_grads = jax.grad(lambda c: learner.critic_loss(c, state.target_actor_params,
                                                     state.target_critic_params, batch, key, 1,
                                                     member_hyperparams(config))[0])(
        state.critic_params)
    c_updates, _ = optax.adam(config.critic_lr).update(c_grads, state.critic_opt_state)
    critic_params = optax.apply_updates(state.critic_params, c_updates)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7),
                 new_state.critic_params, critic_params)
    a_grads = jax.grad(lambda a: learner.actor_loss(a, critic_params, batch.obs, 1)[0])(
        state.actor_params)
    a_updates, _ = optax.adam(config.actor_lr).update(a_grads, state.actor_opt_state)
    actor_params = optax.apply_updates(state.actor_params, a_updates)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7),
                 new_state.actor_params, actor_params)
    # Polyak: target <- xi * online + (1 - xi) * target
    xi = config.target_smoothing
    jax.tree.map(lambda t, o, old: np.testing.assert_allclose(t, xi * o + (1 - xi) * old, rtol=1e-5,
                                                              atol=1e-7),
                 new_state.target_critic_params, new_state.critic_params, state.target_critic_params)
    assert int(critic_updates(new_state)) == 1


@pytest.mark.parametrize("head", ["free", "monotone"])
def test_update_decreases_critic_loss_on_fixed_batch(setup, head):
    config, _, _, batch = setup
    config = dataclasses.replace(config, critic_lr=1e-3, quantile_head=head)
    learner = make_learner(config, OBS, ACT)
    state = learner.init(jax.random.PRNGKey(0), member_hyperparams(config))
    update = jax.jit(learner.step)
    key = jax.random.PRNGKey(7)
    first = None
    for _ in range(100):
        state, metrics = update(state, batch, key, 1, member_hyperparams(config))
        first = float(metrics["critic_loss"]) if first is None else first
    assert float(metrics["critic_loss"]) < 0.5 * first
    assert np.isfinite(float(metrics["actor_loss"]))


def test_update_serves_changing_k_without_retrace(setup):
    config, learner, state, batch = setup
    traces = []

    def counted(state, batch, key, k):
        traces.append(1)
        return learner.step(state, batch, key, k, member_hyperparams(config))

    update = jax.jit(counted)
    for k in range(0, 8):
        state, _ = update(state, batch, jax.random.PRNGKey(k), jnp.int32(k))
    assert len(traces) == 1


def test_bfloat16_target_pass_is_close_to_float32(setup):
    """target_dtype=bfloat16 only rounds the target critic's matmuls: the target stays float32 and
    within bf16 rounding (8 bits of mantissa) of the float32 one."""
    config, _, state, batch = setup
    key = jax.random.PRNGKey(5)
    targets = {}
    for dtype in ("float32", "bfloat16"):
        learner = make_learner(dataclasses.replace(config, target_dtype=dtype), OBS, ACT)
        targets[dtype] = learner.bellman_target(state.target_actor_params,
                                                state.target_critic_params, batch, key,
                                                member_hyperparams(config))
    assert targets["bfloat16"].dtype == jnp.float32
    error = jnp.linalg.norm(targets["bfloat16"] - targets["float32"]) / jnp.linalg.norm(
        targets["float32"])
    assert 0 < float(error) < 2e-2


@pytest.fixture
def monotone_setup(setup):
    config, _, state, batch = setup
    config = dataclasses.replace(config, quantile_head="monotone")
    learner = make_learner(config, OBS, ACT)
    state = learner.init(jax.random.PRNGKey(0), member_hyperparams(config))
    state = state.replace(
        target_critic_params=jax.tree.map(lambda x: x * 0.9, state.critic_params),
        target_actor_params=jax.tree.map(lambda x: x * 1.1, state.actor_params))
    return config, learner, state, batch


def test_monotone_head_skips_every_sort_and_matches_the_sorting_equations(monotone_setup):
    """With quantile_head=monotone the update holds no sort, and its target, loss and Q_clip are those
    the sorting equations give on the same critic outputs."""
    config, learner, state, batch = monotone_setup
    actor, critic = learner.policy.module, learner.critic
    key, k = jax.random.PRNGKey(3), 2
    # the target against the per-sample reference, which sorts
    key_s, key_next = jax.random.split(key)
    mc = dict(num_samples=config.mc_samples, mean=config.mc_noise_mean, std=config.mc_noise_std,
              clip=True)
    a_mc = sample_mc_actions(key_s, batch.action, **mc)
    a_next_mc = sample_mc_actions(key_next, actor.apply(state.target_actor_params, batch.next_obs),
                                  **mc)
    q = lambda o, a: np.asarray(critic.apply(state.target_critic_params, o, a))
    want = np_target(q(batch.obs, batch.action),
                     np.stack([q(batch.obs, a_mc[:, j]) for j in range(config.mc_samples)], 1),
                     np.stack([q(batch.next_obs, a_next_mc[:, j]) for j in range(config.mc_samples)], 1),
                     np.asarray(batch.reward), config.discount * (1 - np.asarray(batch.terminated)),
                     config.eta)
    target = learner.bellman_target(state.target_actor_params, state.target_critic_params, batch, key,
                                    member_hyperparams(config))
    np.testing.assert_allclose(target, want, rtol=1e-4, atol=1e-5)
    # the loss and Q_clip equal the sorting versions exactly: the outputs come ascending
    quantiles = critic.apply(state.critic_params, batch.obs, batch.action)
    loss, _ = learner.critic_loss(state.critic_params, state.target_actor_params,
                                  state.target_critic_params, batch, key, k,
                                  member_hyperparams(config))
    np.testing.assert_array_equal(loss, losses.clipped_quantile_huber_loss(quantiles, target, k))
    np.testing.assert_array_equal(learner.q_clip(state.critic_params, batch.obs, batch.action, k),
                                  losses.clipped_mean(quantiles, k))
    # no sort left in the compiled update; the free head's update with XLA's sort has them
    jaxpr = lambda lr, st: str(jax.make_jaxpr(lr.step)(st, batch, key, k, member_hyperparams(config)))
    assert "sort" not in jaxpr(learner, state)
    free = make_learner(dataclasses.replace(config, quantile_head="free", sort_kernel="xla"), OBS, ACT)
    assert "sort" in jaxpr(free, free.init(jax.random.PRNGKey(0), member_hyperparams(config)))

