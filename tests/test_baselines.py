"""The baselines' math against NumPy references written from their papers, on fixed batches: DDPG
and TD3 (td3.py), SAC (sac.py), TQC (tqc.py), SDPG (sdpg.py); and each learner's one update
against those references recomputed from its own networks' outputs.

Planted bugs run against this module (2026-12-18; each edit undone after), and the test that
failed for each:
- SAC's actor ascending the max of its twin critics, or its first critic alone, instead of their
  min; TQC's actor ascending one critic's atoms instead of all; SAC's actor on the target critics;
  SAC's Polyak step from the critics before their step:
  test_the_actor_ascends_the_stepped_online_critics_and_the_targets_track_them[sac / tqc];
- DDPG/TD3's actor on the target critic; the target actor never updated:
  test_the_actor_ascends_the_stepped_online_critics_and_the_targets_track_them[ddpg];
- SAC's temperature fixed at 1 inside the target: test_soft_baselines_critic_loss_from_their_networks[sac];
- SDPG's actor on the critic before its step; SDPG's loss without the sort:
  test_sdpg_update_from_its_generator.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kdac_jax import algorithms, networks
from kdac_jax.agent import member_hyperparams
from kdac_jax.algorithms import sac, sdpg, td3, tqc
from kdac_jax.config import ALGORITHMS, foreign_fields, make_config
from kdac_jax.learner import Step

from conftest import random_transitions

OBS, ACT, B = 5, 3, 16
RNG = np.random.default_rng(0)


def make_batch(key):
    return random_transitions(key, B, OBS, ACT)


def baseline_config(algorithm, **overrides):
    """Small networks and 8 atoms, with `overrides`; of both, the fields `algorithm` does not read
    are left out (tests pass e.g. TQC's num_critics for SAC and TQC alike)."""
    values = {"num_quantiles": 8, "actor_hidden": (16, 16), "critic_hidden": (16, 16), **overrides}
    foreign = foreign_fields(algorithm)
    return make_config({"env": "point_mass", "algorithm": algorithm,
                        **{k: v for k, v in values.items() if k not in foreign}})


def np_huber_quantile_loss(q, target):
    """TQC's loss, one term at a time: q [C, B, N], target [B, M]."""
    num_critics, batch, n = q.shape
    total, count = 0.0, 0
    for c in range(num_critics):
        for b in range(batch):
            for i in range(n):
                tau = (2 * i + 1) / (2 * n)
                for y in target[b]:
                    u = y - q[c, b, i]
                    huber = abs(u) - 0.5 if abs(u) > 1 else 0.5 * u * u
                    total += abs(tau - (1.0 if u < 0 else 0.0)) * huber
                    count += 1
    return total / count


def test_clipped_double_q_target_and_twin_loss():
    q_next, q = RNG.normal(size=(2, B)), RNG.normal(size=(2, B))
    reward, discount = RNG.normal(size=B), 0.99 * (RNG.random(B) > 0.3)
    want = np.array([reward[b] + discount[b] * min(q_next[0, b], q_next[1, b]) for b in range(B)])
    got = td3.clipped_double_q_target(jnp.asarray(q_next), jnp.asarray(reward), jnp.asarray(discount))
    np.testing.assert_allclose(got, want, rtol=1e-6)
    loss = sum(np.mean((q[c] - want) ** 2) for c in range(2))
    np.testing.assert_allclose(td3.twin_critic_loss(jnp.asarray(q), got), loss, rtol=1e-6)


def test_target_policy_smoothing_noise_is_clipped_then_the_action():
    action = jnp.full((4000, ACT), 0.9)
    smoothed = np.asarray(td3.smoothed_action(jax.random.PRNGKey(0), action, 0.2, 0.5))
    assert smoothed.max() == 1.0 and smoothed.min() >= 0.9 - 0.5 - 1e-6
    noise = np.asarray(td3.smoothed_action(jax.random.PRNGKey(0), jnp.zeros((4000, ACT)), 0.2, 0.5))
    assert np.abs(noise).max() <= 0.5 and 0.17 < noise.std() < 0.2  # N(0, 0.2) clipped at 2.5 sigma


def test_squashed_gaussian_log_prob_is_the_change_of_variables():
    mean, log_std = RNG.normal(size=(64, ACT)), RNG.uniform(-2, 0.5, size=(64, ACT))
    action, log_prob = networks.sample_squashed(jnp.asarray(mean), jnp.asarray(log_std),
                                                jax.random.PRNGKey(3))
    action, log_prob = np.asarray(action, np.float64), np.asarray(log_prob, np.float64)
    u = np.arctanh(np.clip(action, -1 + 1e-7, 1 - 1e-7))
    std = np.exp(log_std)
    gaussian = -0.5 * ((u - mean) / std) ** 2 - np.log(std * np.sqrt(2 * np.pi))
    want = np.sum(gaussian - np.log(1 - np.tanh(u) ** 2), axis=-1)
    np.testing.assert_allclose(log_prob, want, rtol=2e-3, atol=2e-3)


def test_soft_target_loss_and_temperature():
    q_next, q = RNG.normal(size=(2, B, 1)), RNG.normal(size=(2, B, 1))
    log_prob, reward = RNG.normal(size=B), RNG.normal(size=B)
    discount, alpha = 0.99 * (RNG.random(B) > 0.3), 0.3
    want = reward + discount * (np.minimum(q_next[0, :, 0], q_next[1, :, 0]) - alpha * log_prob)
    got = sac.soft_td_target(*map(jnp.asarray, (q_next, log_prob, alpha, reward, discount)))
    np.testing.assert_allclose(got, want, rtol=1e-5)
    loss = 0.5 * sum(np.mean((q[c, :, 0] - want) ** 2) for c in range(2))
    np.testing.assert_allclose(sac.twin_soft_critic_loss(jnp.asarray(q), got), loss, rtol=1e-5)
    # d/d log_alpha of -mean(log_alpha (log pi + H)) = -mean(log pi + H): alpha rises when the
    # entropy -mean(log pi) is below H
    grad = jax.grad(sac.temperature_loss)(jnp.float32(0.1), jnp.asarray(log_prob), -3.0)
    np.testing.assert_allclose(grad, -np.mean(log_prob - 3.0), rtol=1e-5)


def test_truncated_mixture_target_and_quantile_huber_loss():
    q_next, q = RNG.normal(size=(3, B, 8)), RNG.normal(size=(3, B, 8))
    log_prob, reward = RNG.normal(size=B), RNG.normal(size=B)
    discount, alpha, kept = 0.99 * (RNG.random(B) > 0.3), 0.2, (8 - 2) * 3
    want = np.stack([reward[b] + discount[b] * (np.sort(q_next[:, b].ravel())[:kept] - alpha * log_prob[b])
                     for b in range(B)])
    got = tqc.truncated_mixture_target(*map(jnp.asarray, (q_next, log_prob, alpha, reward, discount)),
                                       kept)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(tqc.quantile_huber_loss(jnp.asarray(q), got),
                               np_huber_quantile_loss(q, want), rtol=1e-5)


def test_tqc_drops_its_share_of_each_critic():
    assert tqc.dropped_per_critic(baseline_config("tqc", num_quantiles=200)) == 16
    assert tqc.dropped_per_critic(baseline_config("tqc", num_quantiles=25)) == 2


def first_update(algorithm, **overrides):
    config = baseline_config(algorithm, **overrides)
    learner = algorithms.make_learner(config, OBS, ACT)
    state = learner.init(jax.random.PRNGKey(0), member_hyperparams(config))
    # targets unlike the online networks, as after some training
    state = state.replace(target_critic_params=jax.tree.map(lambda x: 0.9 * x, state.critic_params))
    if hasattr(state, "target_actor_params"):
        state = state.replace(target_actor_params=jax.tree.map(lambda x: 1.1 * x, state.actor_params))
    batch, key = make_batch(jax.random.PRNGKey(1)), jax.random.PRNGKey(2)
    new_state, metrics = jax.jit(learner.update)(state, batch, key, Step.at(), member_hyperparams(config))
    return config, learner, state, batch, key, new_state, metrics


@pytest.mark.parametrize("algorithm", ["ddpg", "td3"])
def test_deterministic_baselines_critic_loss_from_their_networks(algorithm):
    config, _, state, batch, key, _, metrics = first_update(algorithm)
    num_critics = 1 if algorithm == "ddpg" else 2
    actor = networks.Actor(ACT, config.actor_hidden)
    critic = networks.CriticEnsemble(num_critics, 1, config.critic_hidden)
    next_action = np.asarray(actor.apply(state.target_actor_params, batch.next_obs))
    if algorithm == "td3":  # the same noise the learner draws from its key
        eps = np.clip(0.2 * np.asarray(jax.random.normal(key, next_action.shape)), -0.5, 0.5)
        next_action = np.clip(next_action + eps, -1, 1)
    q_next = np.asarray(critic.apply(state.target_critic_params, batch.next_obs, next_action))[..., 0]
    discount = 0.99 * (1 - np.asarray(batch.terminated))
    y = np.asarray(batch.reward) + discount * q_next.min(axis=0)
    q = np.asarray(critic.apply(state.critic_params, batch.obs, batch.action))[..., 0]
    np.testing.assert_allclose(metrics["critic_loss"], np.sum(np.mean((q - y) ** 2, axis=1)),
                               rtol=1e-5)


def test_td3_steps_the_actor_and_targets_every_second_step_and_ddpg_every_step():
    for algorithm, moves in (("td3", [False, True, False, True]), ("ddpg", [True] * 4)):
        config = baseline_config(algorithm)
        learner = algorithms.make_learner(config, OBS, ACT)
        state, update = learner.init(jax.random.PRNGKey(0), member_hyperparams(config)), jax.jit(learner.update)
        for step, expected in enumerate(moves):
            new, _ = update(state, make_batch(jax.random.PRNGKey(step)), jax.random.PRNGKey(9),
                            Step.at(env_steps=1000, grad_steps=step), member_hyperparams(config))
            changed = lambda a, b: any(bool(jnp.any(x != y)) for x, y in
                                       zip(jax.tree.leaves(a), jax.tree.leaves(b)))
            assert changed(new.critic_params, state.critic_params)
            assert changed(new.actor_params, state.actor_params) == expected, (algorithm, step)
            assert changed(new.target_critic_params, state.target_critic_params) == expected
            state = new


def test_sdpg_sample_target():
    z_next, reward = RNG.normal(size=(B, 8)), RNG.normal(size=B)
    discount = 0.99 * (RNG.random(B) > 0.3)
    want = np.stack([[reward[b] + discount[b] * z for z in z_next[b]] for b in range(B)])
    np.testing.assert_allclose(sdpg.sample_target(*map(jnp.asarray, (z_next, reward, discount))),
                               want, rtol=1e-5, atol=1e-6)


def test_sdpg_update_from_its_generator():
    """SDPG's first update recomputed from its networks: the generator reads (s, a, eps_i), one
    noise value per row, one sample out; the critic loss is the quantile Huber loss between the
    *sorted* online samples and target samples drawn with fresh noise from the target networks;
    the actor ascends the mean sample of the online critic after its step; targets Polyak."""
    config, _, state, batch, key, new_state, metrics = first_update("sdpg")
    n = config.num_quantiles
    actor = networks.Actor(ACT, config.actor_hidden)
    critic = networks.QuantileCritic(1, config.critic_hidden)

    def generate(params, obs, action, k):  # one pass per noise value, as the paper's G(s, a, eps)
        noise = np.asarray(jax.random.normal(k, (B, n)))
        return np.stack([np.asarray(critic.apply(params, obs, np.concatenate(
            [action, noise[:, i:i + 1]], -1)))[:, 0] for i in range(n)], axis=-1)
    critic_key, actor_key = jax.random.split(key)
    target_key, online_key = jax.random.split(critic_key)
    next_action = np.asarray(actor.apply(state.target_actor_params, batch.next_obs))
    discount = 0.99 * (1 - np.asarray(batch.terminated))
    y = np.asarray(batch.reward)[:, None] + discount[:, None] * generate(
        state.target_critic_params, batch.next_obs, next_action, target_key)
    z = np.sort(generate(state.critic_params, batch.obs, np.asarray(batch.action), online_key), -1)
    np.testing.assert_allclose(metrics["critic_loss"], np_huber_quantile_loss(z[None], y), rtol=1e-4)
    # the actor's loss reads the online critic as its step left it, at the actor before its step
    action = np.asarray(actor.apply(state.actor_params, batch.obs))
    want = -np.mean(generate(new_state.critic_params, batch.obs, action, actor_key))
    np.testing.assert_allclose(metrics["actor_loss"], want, rtol=1e-4)
    moved = lambda a, b: any(bool(jnp.any(x != y)) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))
    assert moved(new_state.actor_params, state.actor_params)  # every step
    for online, target, old in (("critic_params", "target_critic_params", "target_critic_params"),
                                ("actor_params", "target_actor_params", "target_actor_params")):
        for new_t, new_o, old_t in zip(*(jax.tree.leaves(getattr(x, f)) for x, f in (
                (new_state, target), (new_state, online), (state, old)))):
            np.testing.assert_allclose(new_t, 0.005 * new_o + 0.995 * old_t, rtol=1e-5, atol=1e-7)
    # Q estimate: the mean of n samples, fixed noise (a function of the critic alone)
    value = algorithms.make_learner(config, OBS, ACT).value
    first = value(new_state, batch.obs, batch.action, jnp.int32(0), {})
    np.testing.assert_array_equal(first, value(new_state, batch.obs, batch.action, jnp.int32(9), {}))
    assert first.shape == (B,)


@pytest.mark.parametrize("algorithm", ["sac", "tqc"])
def test_soft_baselines_critic_loss_from_their_networks(algorithm):
    config, _, state, batch, key, new_state, metrics = first_update(algorithm, num_critics=3,
                                                                   init_alpha=0.5)
    num_critics, outputs = (2, 1) if algorithm == "sac" else (3, 8)
    actor = networks.GaussianActor(ACT, config.actor_hidden)
    critic = networks.CriticEnsemble(num_critics, outputs, config.critic_hidden)
    critic_key, _ = jax.random.split(key)
    next_action, log_prob = networks.sample_squashed(*actor.apply(state.actor_params, batch.next_obs),
                                                     critic_key)
    q_next = np.asarray(critic.apply(state.target_critic_params, batch.next_obs, next_action))
    log_prob, alpha = np.asarray(log_prob), config.init_alpha
    discount = 0.99 * (1 - np.asarray(batch.terminated))
    reward = np.asarray(batch.reward)
    q = np.asarray(critic.apply(state.critic_params, batch.obs, batch.action))
    if algorithm == "sac":
        y = reward + discount * (q_next[..., 0].min(axis=0) - alpha * log_prob)
        want = 0.5 * np.sum(np.mean((q[..., 0] - y) ** 2, axis=1))
    else:
        kept = (8 - 1) * 3  # round(0.08 x 8) = 1 dropped per critic
        y = np.stack([reward[b] + discount[b] * (np.sort(q_next[:, b].ravel())[:kept] - alpha * log_prob[b])
                      for b in range(B)])
        want = np_huber_quantile_loss(q, y)
    np.testing.assert_allclose(metrics["critic_loss"], want, rtol=1e-4)
    assert float(metrics["alpha"]) == pytest.approx(alpha)
    # the temperature steps along -mean(log pi + H): up while the entropy is below -|A|
    entropy = float(metrics["entropy"])
    assert (float(new_state.log_alpha) > 0) == (entropy < -ACT)


def _polyak_of(new_online, old_target, tau=0.005):
    return jax.tree.map(lambda o, t: tau * o + (1 - tau) * t, new_online, old_target)


def _assert_trees_close(a, b, **tolerance):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_allclose(x, y, **{"rtol": 1e-5, "atol": 1e-7, **tolerance})


@pytest.mark.parametrize("algorithm", ["ddpg", "td3", "sac", "tqc"])
def test_the_actor_ascends_the_stepped_online_critics_and_the_targets_track_them(algorithm):
    """Each baseline's actor loss recomputed from its networks: the online critics as their step
    left them (not the targets, not before the step), combined as its paper says (DDPG, TD3: Q_1;
    SAC: the min of the two; TQC: the mean of every atom), with the temperature itself (0.5 here,
    not 1); the target critics and the target actor are Polyak averages of the stepped online ones
    (TD3 on its delayed step)."""
    overrides = {"num_critics": 3, "init_alpha": 0.5} if algorithm in ("sac", "tqc") else {}
    config = baseline_config(algorithm, **overrides)
    learner = algorithms.make_learner(config, OBS, ACT)
    state = learner.init(jax.random.PRNGKey(0), member_hyperparams(config))
    state = state.replace(target_critic_params=jax.tree.map(lambda x: 0.9 * x, state.critic_params))
    if hasattr(state, "target_actor_params"):
        state = state.replace(target_actor_params=jax.tree.map(lambda x: 1.1 * x, state.actor_params))
    batch, key = make_batch(jax.random.PRNGKey(1)), jax.random.PRNGKey(2)
    new, metrics = jax.jit(learner.update)(state, batch, key, Step.at(grad_steps=1),  # TD3's delayed step
                                            member_hyperparams(config))
    if algorithm in ("ddpg", "td3"):
        critic = networks.CriticEnsemble(1 if algorithm == "ddpg" else 2, 1, config.critic_hidden)
        action = networks.Actor(ACT, config.actor_hidden).apply(state.actor_params, batch.obs)
        want = -np.mean(np.asarray(critic.apply(new.critic_params, batch.obs, action))[0, :, 0])
        _assert_trees_close(new.target_actor_params, _polyak_of(new.actor_params, state.target_actor_params))
    else:
        num_critics, outputs = (2, 1) if algorithm == "sac" else (3, 8)
        critic = networks.CriticEnsemble(num_critics, outputs, config.critic_hidden)
        actor = networks.GaussianActor(ACT, config.actor_hidden)
        _, actor_key = jax.random.split(key)
        action, log_prob = networks.sample_squashed(*actor.apply(state.actor_params, batch.obs), actor_key)
        q = np.asarray(critic.apply(new.critic_params, batch.obs, action))
        estimate = q[..., 0].min(axis=0) if algorithm == "sac" else q.mean(axis=(0, 2))
        want = np.mean(0.5 * np.asarray(log_prob) - estimate)
    np.testing.assert_allclose(metrics["actor_loss"], want, rtol=1e-4, atol=1e-6)
    _assert_trees_close(new.target_critic_params, _polyak_of(new.critic_params, state.target_critic_params))


@pytest.mark.parametrize("algorithm", [name for name in ALGORITHMS if name != "kdac"])
def test_evaluation_policy_is_deterministic_and_bounded(algorithm):
    config = baseline_config(algorithm)
    learner = algorithms.make_learner(config, OBS, ACT)
    state = learner.init(jax.random.PRNGKey(0), member_hyperparams(config))
    obs = make_batch(jax.random.PRNGKey(1)).obs
    first, second = learner.policy(state.actor_params, obs), learner.policy(state.actor_params, obs)
    np.testing.assert_array_equal(first, second)
    assert first.shape == (B, ACT) and float(jnp.max(jnp.abs(first))) <= 1.0
    acted = [learner.act(state, obs, jax.random.PRNGKey(k), member_hyperparams(config)) for k in (1, 2)]
    assert float(jnp.max(jnp.abs(acted[0]))) <= 1.0
    assert bool(jnp.any(acted[0] != acted[1]))  # exploration: noise or sampling
    assert learner.value(state, obs, first, jnp.int32(0), {}).shape == (B,)


@pytest.mark.parametrize("algorithm", list(ALGORITHMS))
def test_bfloat16_matmuls_reach_every_product_of_each_update(algorithm):
    """matmul_dtype=bfloat16: every matrix product of an update (forward and backward, targets
    included) takes bfloat16 operands and a float32 result; the update's losses and new
    parameters are float32, finite and close to the float32 update's."""
    from test_networks import dot_operand_dtypes

    results = {}
    for dtype in ("float32", "bfloat16"):
        config = baseline_config(algorithm, matmul_dtype=dtype, mc_samples=4)
        learner = algorithms.make_learner(config, OBS, ACT)
        state = learner.init(jax.random.PRNGKey(0), member_hyperparams(config))
        args = (state, make_batch(jax.random.PRNGKey(1)), jax.random.PRNGKey(2), Step.at(),
                member_hyperparams(config))
        dots = dot_operand_dtypes(learner.update, *args)
        assert dots and all(d == (dtype, dtype, "float32") for d in dots), (dtype, sorted(set(dots)))
        results[dtype] = jax.jit(learner.update)(*args)
    (mixed, mixed_metrics), (plain, plain_metrics) = results["bfloat16"], results["float32"]
    for new, ref in zip(jax.tree.leaves(mixed.critic_params), jax.tree.leaves(plain.critic_params)):
        assert new.dtype == jnp.float32 and bool(jnp.all(jnp.isfinite(new)))
        np.testing.assert_allclose(new, ref, rtol=0.05, atol=2e-3)
    loss, ref_loss = (float(m["critic_loss"]) for m in (mixed_metrics, plain_metrics))
    assert np.isfinite(loss) and loss != ref_loss and abs(loss - ref_loss) < 2e-2 * abs(ref_loss)


def test_a_soft_actor_critic_variant_is_its_critics_and_target_only():
    """The soft actor-critic's pieces take a variant without copying them: REDQ's target, the min
    over a random pair of an ensemble of 4 critics, drawn with the key the target receives."""
    config = make_config({"env": "point_mass", "algorithm": "sac", "batch_size": B, "warmup_steps": B,
                          "actor_hidden": [16], "critic_hidden": [16]})
    pairs = []

    def random_pair_target(q_next, log_prob, alpha, reward, discount, key):
        pair = jax.random.choice(key, q_next.shape[0], (2,), replace=False)
        pairs.append(pair)
        return sac.soft_td_target(q_next[pair], log_prob, alpha, reward, discount)

    soft = sac.SoftCritic(module=networks.CriticEnsemble(4, 1, (16,)), target=random_pair_target,
                          loss=sac.twin_soft_critic_loss, estimate=lambda q: jnp.mean(q[..., 0], axis=0))
    learner = sac.make_soft_actor_critic(config, OBS, ACT, soft)
    state = learner.init(jax.random.PRNGKey(0), member_hyperparams(config))
    batch = random_transitions(jax.random.PRNGKey(1), B, OBS, ACT)
    new, metrics = learner.update(state, batch, jax.random.PRNGKey(2), Step.at(B, 0), member_hyperparams(config))
    assert jax.tree.leaves(new.critic_params)[0].shape[0] == 4 and np.isfinite(metrics["critic_loss"])
    chosen = np.asarray(pairs[-1])
    assert len(set(chosen.tolist())) == 2 and all(0 <= c < 4 for c in chosen)
