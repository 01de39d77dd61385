"""DDPG and TD3, the paper's deterministic-actor baselines, on the same trainer as KDAC.

- DDPG (Lillicrap et al. 2016, "Continuous control with deep reinforcement learning"): one critic,
  y = r + gamma (1 - d) Q'(s', pi'(s')), the actor ascends Q(s, pi(s)), both targets Polyak-averaged
  after every step.
- TD3 (Fujimoto et al. 2018, "Addressing Function Approximation Error in Actor-Critic Methods"):
  twin critics and the clipped double-Q target y = r + gamma (1 - d) min_i Q'_i(s', a~'),
  a~' = clip(pi'(s') + clip(eps, -c, c), -1, 1), eps ~ N(0, sigma^2) (target policy smoothing,
  `policy_noise`, `noise_clip`); the actor ascends Q_1 and it and the targets step once every
  `policy_delay` critic steps.
Settings shared with KDAC (the paper's Table II): networks, learning rates, batch, buffer, tau =
`target_smoothing`, gamma, warmup; exploration N(0, 0.1) on the online actor (the shared acting fields' defaults, which `td3_settings` keeps).
Fields read: those, plus TD3's own (`td3_settings`).
"""

import jax
import jax.numpy as jnp

from kdac_jax.learner import (ActorCriticState, Learner, action_saturation,
                              actor_critic_finite_parts, adam_step, deterministic_act,
                              deterministic_policy, gradient_step, init_actor_critic, optimizers,
                              polyak, Step)
from kdac_jax.networks import CriticEnsemble
from kdac_jax.replay_buffer import Transition


def clipped_double_q_target(q_next, reward, discount):
    """y = r + discount * min_i Q'_i(s', a'): q_next [C, B] (C = 1: DDPG's target) -> [B]."""
    return reward + discount * jnp.min(q_next, axis=0)


def twin_critic_loss(q, target):
    """sum_i mean_b (Q_i(s, a) - y)^2, TD3's critic loss (with C = 1, DDPG's): q [C, B], target [B]."""
    return jnp.sum(jnp.mean((q - target[None]) ** 2, axis=1))


def smoothed_action(key, action, noise, noise_clip):
    """Target policy smoothing: clip(a + clip(eps, -c, c), -1, 1), eps ~ N(0, noise^2)."""
    eps = jnp.clip(noise * jax.random.normal(key, action.shape), -noise_clip, noise_clip)
    return jnp.clip(action + eps, -1.0, 1.0)


def make_policy(config, action_size: int):
    return deterministic_policy(config, action_size)


def _make(config, obs_size: int, action_size: int, num_critics: int, smoothing: bool,
          policy_delay: int) -> Learner:
    policy = make_policy(config, action_size)
    critic = CriticEnsemble(num_critics, 1, tuple(config.critic_hidden), config.critic_layer_norm,
                            config.matmul_dtype)
    q_values = lambda params, obs, action: critic.apply(params, obs, action)[..., 0]  # [C, B]
    def init(key, hparams) -> ActorCriticState:
        return init_actor_critic(config, key, policy, critic, obs_size, action_size)

    def critic_loss(critic_params, state: ActorCriticState, batch: Transition, key, hparams):
        next_action = policy.apply(state.target_actor_params, batch.next_obs)
        if smoothing:  # TD3's smoothing noise and clip: traced (a sweep may vary them)
            next_action = smoothed_action(key, next_action, hparams["policy_noise"], hparams["noise_clip"])
        target = jax.lax.stop_gradient(clipped_double_q_target(
            q_values(state.target_critic_params, batch.next_obs, next_action), batch.reward,
            hparams["discount"] * (1.0 - batch.terminated)))
        q = q_values(critic_params, batch.obs, batch.action)
        return twin_critic_loss(q, target), {"q_mean": jnp.mean(q), "target_mean": jnp.mean(target)}

    def actor_loss(actor_params, critic_params, obs):
        action = policy.apply(actor_params, obs)
        q = q_values(critic_params, obs, action)[0]  # Q_1, as TD3 (and DDPG's only critic)
        return -jnp.mean(q), {"action_saturation": action_saturation(action)}

    def update(state: ActorCriticState, batch: Transition, key, step: Step, hparams):
        actor_opt, critic_opt = optimizers(config, hparams)
        smoothing = hparams["target_smoothing"]
        c_loss, c_aux, critic_params, critic_opt_state = gradient_step(
            critic_loss, critic_opt, state.critic_params, state.critic_opt_state, state, batch, key,
            hparams)
        state = state.replace(critic_params=critic_params, critic_opt_state=critic_opt_state)
        # the actor's loss is logged every step; its gradient is taken only on the delayed steps
        a_loss, a_aux = actor_loss(state.actor_params, critic_params, batch.obs)

        def actor_and_targets(state: ActorCriticState) -> ActorCriticState:
            a_grads = jax.grad(lambda p: actor_loss(p, state.critic_params, batch.obs)[0])(
                state.actor_params)
            actor_params, actor_opt_state = adam_step(actor_opt, a_grads, state.actor_opt_state,
                                                      state.actor_params)
            return state.replace(
                actor_params=actor_params, actor_opt_state=actor_opt_state,
                target_actor_params=polyak(config, actor_params, state.target_actor_params, smoothing),
                target_critic_params=polyak(config, state.critic_params, state.target_critic_params,
                                            smoothing))

        # on the step count every agent shares: one side runs, also with agents vmapped (`Step`)
        delayed = step.grad_steps % policy_delay == policy_delay - 1
        state = jax.lax.cond(delayed, actor_and_targets, lambda s: s, state)
        metrics = {"critic_loss": c_loss, "actor_loss": a_loss, **c_aux, **a_aux}
        return state, metrics

    def value(state: ActorCriticState, obs, action, env_steps, hparams):
        """Q_1(s, a), the critic the actor ascends."""
        return q_values(state.critic_params, obs, action)[0]

    return Learner(init=init, update=update, act=deterministic_act(config, policy),
                   policy=policy.apply, value=value, finite_parts=actor_critic_finite_parts, last_metrics=(),
                   obs_size=obs_size, action_size=action_size)


def make_ddpg_learner(config, obs_size: int, action_size: int) -> Learner:
    """DDPG: one critic, no target smoothing, the actor and targets step every critic step."""
    return _make(config, obs_size, action_size, num_critics=1, smoothing=False, policy_delay=1)


def make_td3_learner(config, obs_size: int, action_size: int) -> Learner:
    """TD3: twin critics, target policy smoothing, the actor and targets every policy_delay steps."""
    return _make(config, obs_size, action_size, num_critics=2, smoothing=True,
                 policy_delay=config.policy_delay)
