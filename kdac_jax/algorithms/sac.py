"""SAC, the paper's stochastic-actor baseline (Haarnoja et al. 2018, "Soft Actor-Critic Algorithms
and Applications", the second version: twin critics, no value network, a learned temperature), and
the soft actor-critic update that TQC (`kdac_jax.algorithms.tqc`) shares.

- critic: y = r + gamma (1 - d) (min_i Q'_i(s', a') - alpha log pi(a'|s')), a' ~ pi(.|s'), loss
  sum_i 1/2 mean (Q_i(s, a) - y)^2;
- actor: a tanh-squashed Gaussian (`networks.GaussianActor`), loss mean(alpha log pi(a|s) -
  min_i Q_i(s, a)), a ~ pi(.|s) reparameterised, against the critics just updated;
- temperature: loss -mean(log alpha (log pi(a|s) + H)), target entropy H = -|A|;
- the target critics are Polyak-averaged after every step; there is no target actor. It acts by
  sampling pi(.|s) and is evaluated with its mean action tanh(mu(s)).
Settings shared with KDAC (Table II): networks, learning rates, batch, buffer, tau =
`target_smoothing`, gamma, warmup. Fields read: those, plus its own (`sac_settings`).
"""

import dataclasses
from typing import Callable

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax import struct

from kdac_jax.learner import (adam, Learner, Policy, Step, action_saturation, adam_step,
                              gradient_step, optimizers, polyak)
from kdac_jax.networks import CriticEnsemble, GaussianActor, sample_squashed
from kdac_jax.replay_buffer import Transition


@struct.dataclass
class SoftState:
    actor_params: dict
    critic_params: dict
    target_critic_params: dict
    log_alpha: jax.Array
    actor_opt_state: optax.OptState
    critic_opt_state: optax.OptState
    alpha_opt_state: optax.OptState


@dataclasses.dataclass(frozen=True)
class SoftCritic:
    """What distinguishes one soft actor-critic from another (SAC, TQC): the critics and
    - `target(q_next [C, B, M], log_prob_next [B], alpha, reward [B], discount [B], key) -> y`,
      `key` a PRNG key of the target's own (for a target over a random subset of the critics);
    - `loss(q [C, B, M], y) -> scalar`;
    - `estimate(q [C, B, M]) -> [B]`: the value the actor ascends (and evaluation reports)."""

    module: nn.Module
    target: Callable
    loss: Callable
    estimate: Callable


def soft_td_target(q_next, log_prob_next, alpha, reward, discount):
    """SAC's y = r + discount (min_i Q'_i(s', a') - alpha log pi(a'|s')): q_next [C, B, 1] -> [B]."""
    return reward + discount * (jnp.min(q_next[..., 0], axis=0) - alpha * log_prob_next)


def twin_soft_critic_loss(q, target):
    """sum_i 1/2 mean_b (Q_i(s, a) - y)^2: q [C, B, 1], target [B]."""
    return 0.5 * jnp.sum(jnp.mean((q[..., 0] - target[None]) ** 2, axis=1))


def temperature_loss(log_alpha, log_prob, target_entropy):
    """-mean(log alpha (log pi(a|s) + H)): alpha grows while the entropy is below H."""
    return -jnp.mean(log_alpha * jax.lax.stop_gradient(log_prob + target_entropy))


def squashed_sample(policy: Policy, actor_params, obs, key):
    """a ~ pi(.|s), reparameterised through the tanh-squashed Gaussian, and log pi(a|s)."""
    return sample_squashed(*policy.module.apply(actor_params, obs), key)


def sampling_act(policy: Policy):
    """Acting by sampling the policy (a stochastic actor's exploration, with no acting noise to
    trace): `act(state, obs, key, hparams)`."""
    return lambda state, obs, key, hparams: squashed_sample(policy, state.actor_params, obs, key)[0]


def temperature_step(alpha_opt, log_alpha, alpha_opt_state, log_prob, target_entropy):
    """One Adam step of log alpha down `temperature_loss`: (new log alpha, new optimiser state)."""
    grad = jax.grad(temperature_loss)(log_alpha, log_prob, target_entropy)
    return adam_step(alpha_opt, grad, alpha_opt_state, log_alpha)


def soft_finite_parts(state, metrics) -> dict:
    """What must stay finite in a soft actor-critic: the critic loss with the online and target
    critics; the actor loss with the actor and log alpha."""
    return {"critic": (metrics["critic_loss"], state.critic_params, state.target_critic_params),
            "actor": (metrics["actor_loss"], state.actor_params, state.log_alpha)}


def make_policy(config, action_size: int) -> Policy:
    """The deterministic policy of a Gaussian actor: its mean action tanh(mu(s))."""
    actor = GaussianActor(action_size, tuple(config.actor_hidden), config.actor_layer_norm,
                          config.matmul_dtype)
    return Policy(module=actor, init=lambda key, obs_size: actor.init(key, jnp.zeros((1, obs_size))),
                  apply=lambda params, obs: jnp.tanh(actor.apply(params, obs)[0]))


def make_soft_actor_critic(config, obs_size: int, action_size: int, soft: SoftCritic) -> Learner:
    """The soft actor-critic `Learner` around `soft`'s critics, target and loss."""
    policy = make_policy(config, action_size)
    critic = soft.module
    target_entropy = -float(action_size)

    sample = lambda actor_params, obs, key: squashed_sample(policy, actor_params, obs, key)

    def init(key, hparams) -> SoftState:
        actor_key, critic_key = jax.random.split(key)
        actor_params = policy.init(actor_key, obs_size)
        critic_params = critic.init(critic_key, jnp.zeros((1, obs_size)), jnp.zeros((1, action_size)))
        log_alpha = jnp.log(hparams["init_alpha"])  # the agent's start value (traced)
        return SoftState(actor_params=actor_params, critic_params=critic_params,
                         target_critic_params=critic_params, log_alpha=log_alpha,
                         # Adam's states do not depend on the rates: the update steps at the
                         # agent's traced actor_lr, critic_lr and alpha_lr
                         actor_opt_state=adam(config, config.actor_lr).init(actor_params),
                         critic_opt_state=adam(config, config.critic_lr).init(critic_params),
                         alpha_opt_state=adam(config, config.alpha_lr).init(log_alpha))

    def critic_loss(critic_params, state: SoftState, batch: Transition, key, discount):
        next_action, next_log_prob = sample(state.actor_params, batch.next_obs, key)
        target = jax.lax.stop_gradient(soft.target(
            critic.apply(state.target_critic_params, batch.next_obs, next_action), next_log_prob,
            jnp.exp(state.log_alpha), batch.reward, discount * (1.0 - batch.terminated),
            jax.random.fold_in(key, 1)))  # the target's own key; `key` samples a' as before
        q = critic.apply(critic_params, batch.obs, batch.action)
        return soft.loss(q, target), {"q_mean": jnp.mean(q), "target_mean": jnp.mean(target)}

    def actor_loss(actor_params, critic_params, alpha, obs, key):
        action, log_prob = sample(actor_params, obs, key)
        q = soft.estimate(critic.apply(critic_params, obs, action))
        return jnp.mean(alpha * log_prob - q), (log_prob, action)

    def update(state: SoftState, batch: Transition, key, step: Step, hparams):
        critic_key, actor_key = jax.random.split(key)
        actor_opt, critic_opt = optimizers(config, hparams)
        c_loss, c_aux, critic_params, critic_opt_state = gradient_step(
            critic_loss, critic_opt, state.critic_params, state.critic_opt_state, state, batch,
            critic_key, hparams["discount"])
        alpha = jnp.exp(state.log_alpha)
        a_loss, (log_prob, action), actor_params, actor_opt_state = gradient_step(
            actor_loss, actor_opt, state.actor_params, state.actor_opt_state, critic_params, alpha,
            batch.obs, actor_key)
        log_alpha, alpha_opt_state = temperature_step(adam(config, hparams["alpha_lr"]), state.log_alpha,
                                                      state.alpha_opt_state, log_prob, target_entropy)
        state = state.replace(
            actor_params=actor_params, critic_params=critic_params,
            target_critic_params=polyak(config, critic_params, state.target_critic_params,
                                        hparams["target_smoothing"]),
            log_alpha=log_alpha, actor_opt_state=actor_opt_state,
            critic_opt_state=critic_opt_state, alpha_opt_state=alpha_opt_state)
        metrics = {"critic_loss": c_loss, "actor_loss": a_loss, "alpha": alpha,
                   "entropy": -jnp.mean(log_prob), "action_saturation": action_saturation(action),
                   **c_aux}
        return state, metrics

    def value(state: SoftState, obs, action, env_steps, hparams):
        return soft.estimate(critic.apply(state.critic_params, obs, action))

    return Learner(init=init, update=update, act=sampling_act(policy), policy=policy.apply,
                   value=value, finite_parts=soft_finite_parts, last_metrics=(), obs_size=obs_size,
                   action_size=action_size)


def make_learner(config, obs_size: int, action_size: int) -> Learner:
    """SAC: two critics of one Q value each, the min of the two in the target and the actor loss."""
    soft = SoftCritic(module=CriticEnsemble(2, 1, tuple(config.critic_hidden),
                                            config.critic_layer_norm, config.matmul_dtype),
                      target=lambda q, log_prob, alpha, reward, discount, key: soft_td_target(
                          q, log_prob, alpha, reward, discount),
                      loss=twin_soft_critic_loss,
                      estimate=lambda q: jnp.min(q[..., 0], axis=0))
    return make_soft_actor_critic(config, obs_size, action_size, soft)
