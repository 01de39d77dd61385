"""SDPG (Singh, Lee and Chen, "Sample-based Distributional Policy Gradient", arXiv 2020, L4DC 2022),
the paper's sample-based distributional baseline, on the same trainer as KDAC.

A DDPG-style actor-critic whose critic is a generator: G(s, a, eps) maps n noise values
eps_1..eps_n ~ N(0, 1) to n samples of the return distribution Z(s, a).
- Target samples z~_j = r + gamma (1 - d) G'(s', pi'(s'), eps~)_j with fresh noise eps~ (one
  critic, no clipping, no twin).
- The online samples z = G(s, a, eps) are sorted; the i-th smallest stands for the quantile at
  tau_i = (2i + 1) / (2n) (the QR-DQN midpoints, as our KDAC critic), and the loss is the quantile
  Huber loss between every sorted online sample and every target sample (eq. 28 of our paper with
  K = 0, `losses.clipped_quantile_huber_loss`); gradients flow through the sort.
- The actor ascends the mean of the generated samples, (1/n) sum_i G(s, pi(s), eps_i).
- Both targets are Polyak-averaged after every step; it explores with N(0, 0.1) on the online
  actor (the defaults of `kdac_jax.settings` for an algorithm that declares none), the KDAC paper's shared settings (Table II).
How the noise enters the network, which the SDPG paper leaves open: one noise value at a time, as
a third input of the critic's first layer beside the state and the action, one output per pass:
z_i = G(s, a, eps_i) over n rows per state-action (`noise_input`; docs/DESIGN.md says why).
Fields read: the shared ones and its own (`sdpg_settings`).
"""

import jax
import jax.numpy as jnp

from kdac_jax import losses
from kdac_jax.learner import (ActorCriticState, Learner, action_saturation,
                              actor_critic_finite_parts, deterministic_act,
                              deterministic_policy, gradient_step, init_actor_critic, optimizers,
                              polyak, Step)
from kdac_jax.networks import QuantileCritic
from kdac_jax.replay_buffer import Transition

VALUE_KEY = 7
"""Seed of the noise with which `value` (the evaluation's Q estimate) generates its samples: fixed,
so that the estimate of a state-action is a function of the critic alone."""


def noise_input(action, noise):
    """The critic's second input block, one row per noise value: the action with one eps_i beside
    it, action [B, A], noise [B, n] -> [B, n, A + 1], so that `QuantileCritic`'s first layer reads
    concat(s, a, eps_i) with its state half computed once per state (obs [B, 1, O] broadcasts)."""
    rows = jnp.broadcast_to(action[:, None, :], (*noise.shape, action.shape[-1]))
    return jnp.concatenate([rows, noise[..., None]], axis=-1)


def sample_target(next_samples, reward, discount):
    """z~_j = r + discount * G'(s', pi'(s'), eps~)_j: next_samples [B, n], reward and discount
    (gamma (1 - d)) [B] -> [B, n], in the generator's order (the loss needs no order of them)."""
    return reward[:, None] + discount[:, None] * next_samples


def make_policy(config, action_size: int):
    return deterministic_policy(config, action_size)


def make_learner(config, obs_size: int, action_size: int) -> Learner:
    policy = make_policy(config, action_size)
    n = config.num_quantiles
    critic = QuantileCritic(1, tuple(config.critic_hidden), config.critic_layer_norm,
                            matmul_dtype=config.matmul_dtype)

    def generate(params, obs, action, key):
        """n return samples per state-action, [B, n], from fresh N(0, 1) noise."""
        noise = jax.random.normal(key, (*action.shape[:-1], n))
        return critic.apply(params, obs[:, None, :], noise_input(action, noise))[..., 0]

    def init(key, hparams) -> ActorCriticState:  # the critic's second input block is the action and noise
        return init_actor_critic(config, key, policy, critic, obs_size, action_size + 1)

    def critic_loss(critic_params, state: ActorCriticState, batch: Transition, key, hparams):
        target_key, online_key = jax.random.split(key)
        next_action = policy.apply(state.target_actor_params, batch.next_obs)
        target = jax.lax.stop_gradient(sample_target(
            generate(state.target_critic_params, batch.next_obs, next_action, target_key),
            batch.reward, hparams["discount"] * (1.0 - batch.terminated)))
        samples = generate(critic_params, batch.obs, batch.action, online_key)
        loss = losses.clipped_quantile_huber_loss(samples, target, 0, hparams["huber_kappa"])  # traced
        return loss, {"q_mean": jnp.mean(samples), "target_mean": jnp.mean(target)}

    def actor_loss(actor_params, critic_params, obs, key):
        action = policy.apply(actor_params, obs)
        return -jnp.mean(generate(critic_params, obs, action, key)), {
            "action_saturation": action_saturation(action)}

    def update(state: ActorCriticState, batch: Transition, key, step: Step, hparams):
        critic_key, actor_key = jax.random.split(key)
        actor_opt, critic_opt = optimizers(config, hparams)
        c_loss, c_aux, critic_params, critic_opt_state = gradient_step(
            critic_loss, critic_opt, state.critic_params, state.critic_opt_state, state, batch,
            critic_key, hparams)
        a_loss, a_aux, actor_params, actor_opt_state = gradient_step(
            actor_loss, actor_opt, state.actor_params, state.actor_opt_state, critic_params,
            batch.obs, actor_key)
        state = state.replace(
            actor_params=actor_params, actor_opt_state=actor_opt_state,
            critic_params=critic_params, critic_opt_state=critic_opt_state,
            target_actor_params=polyak(config, actor_params, state.target_actor_params,
                                       hparams["target_smoothing"]),
            target_critic_params=polyak(config, critic_params, state.target_critic_params,
                                        hparams["target_smoothing"]))
        return state, {"critic_loss": c_loss, "actor_loss": a_loss, **c_aux, **a_aux}

    def value(state: ActorCriticState, obs, action, env_steps, hparams):
        """The mean of the critic's n samples at (s, a), the return estimate the actor ascends."""
        return jnp.mean(generate(state.critic_params, obs, action, jax.random.PRNGKey(VALUE_KEY)),
                        axis=-1)

    return Learner(init=init, update=update, act=deterministic_act(config, policy),
                   policy=policy.apply, value=value, finite_parts=actor_critic_finite_parts, last_metrics=(),
                   obs_size=obs_size, action_size=action_size)
