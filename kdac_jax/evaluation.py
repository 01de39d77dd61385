"""Deterministic evaluation: several full episodes in parallel, each scored until it first ends, and the
overestimation measurement of the paper's Fig. 4: the learner's value estimate (KDAC: Q_clip(s, a))
at the visited state-actions against the discounted return the policy actually obtained from them."""

import chex
import jax
import jax.numpy as jnp

from kdac_jax.envs import VectorEnv

# A return measured from a state fewer than log(tol)/log(gamma) steps before the time limit misses
# more than this fraction of its discount weight; such states are left out of the bias measurement.
TRUNCATION_TOLERANCE = 0.01
# eval/q_bias_before_fall measures the critic on the last this many states before a termination
FALL_WINDOW = 20


def discounted_returns(rewards, alive, discount):
    """G_t = alive_t * (r_t + discount * G_{t+1}), G_T = 0, per column.

    Args:
      rewards: [T, E] reward of step t.
      alive: [T, E] 1.0 while the episode has not ended before step t (its reward counts).
      discount: gamma.
    Returns:
      [T, E] discounted return from each step to the end of its episode (or of the rollout).
    """
    chex.assert_rank([rewards, alive], 2)
    chex.assert_equal_shape([rewards, alive])

    def back(following, step):
        reward, alive_t = step
        value = jnp.where(alive_t > 0, reward + discount * following, 0.0)
        return value, value

    _, returns = jax.lax.scan(back, jnp.zeros(rewards.shape[1]), (rewards, alive), reverse=True)
    return returns


def untruncated_mask(alive, terminated, discount, tolerance=TRUNCATION_TOLERANCE):
    """[T, E] 1.0 where the measured return is (nearly) the true one: the step is in the episode, and
    the episode either terminated within the rollout or the time limit is so far ahead that the
    missing tail weighs at most `tolerance` (discount^(T - t) <= tolerance).

    Args:
      alive: [T, E] as in `discounted_returns`.
      terminated: [E] 1.0 where the episode terminated before the rollout ended.
    """
    chex.assert_rank([alive, terminated], [2, 1])
    steps_left = alive.shape[0] - jnp.arange(alive.shape[0])
    far_from_limit = (discount ** steps_left.astype(jnp.float32)) <= tolerance
    return alive * jnp.maximum(terminated[None, :], far_from_limit[:, None].astype(jnp.float32))


def make_evaluator(venv: VectorEnv, policy):
    """Returns pure `evaluate(actor_params, value, key, discount) -> metrics`.

    venv.num_envs episodes run from fresh resets for at most venv.episode_length steps with the
    deterministic `policy(actor_params, obs)`; rewards count until each episode terminates.
    `value(obs, action) -> [E]` is the learner's estimate of Q (`Learner.value`; KDAC: the
    clipped estimate of eqs. 22, 24); `discount` the agent's gamma (traced: a sweep may vary it),
    at which the returns it is compared with are discounted.
    """

    def evaluate(actor_params, value, key, discount):
        state = venv.reset(key).brax_state

        def step(carry, _):
            obs = carry[0].obs
            action = policy(actor_params, obs)
            carry, (reward, alive) = _advance(venv, carry, action)
            return carry, (reward, alive, value(obs, action))

        ones = jnp.ones((venv.num_envs,))
        (_, alive_after), (rewards, alive, q) = jax.lax.scan(
            step, (state, ones), None, length=venv.episode_length)
        return episode_metrics(rewards, alive, 1.0 - alive_after, q, discount)

    return evaluate


def make_action_baseline(venv: VectorEnv):
    """Returns pure `baseline(key, random_actions) -> (returns [E], lengths [E])`: what an untrained
    agent scores, against which "it learns" is judged. venv.num_envs episodes of uniform random
    actions in [-1, 1] (`random_actions` true) or of zero actions, scored as `make_evaluator` scores
    them (undiscounted, until each episode first ends, at most venv.episode_length steps)."""

    def baseline(key, random_actions):
        reset_key, action_key = jax.random.split(key)
        shape = (venv.num_envs, venv.action_size)

        def step(carry, step_key):
            action = jnp.where(random_actions, jax.random.uniform(step_key, shape, minval=-1, maxval=1),
                               jnp.zeros(shape))
            return _advance(venv, carry, action)

        carry = (venv.reset(reset_key).brax_state, jnp.ones((venv.num_envs,)))
        _, (rewards, alive) = jax.lax.scan(step, carry,
                                           jax.random.split(action_key, venv.episode_length))
        return jnp.sum(rewards * alive, axis=0), jnp.sum(alive, axis=0)

    return baseline


def _advance(venv: VectorEnv, carry, action):
    """One step of every episode: carry (brax state, alive) -> (next carry, (reward, alive before the
    step)); alive drops to 0 once an episode has ended, so its later rewards do not count."""
    brax_state, alive = carry
    nxt = jax.vmap(venv.env.step)(brax_state, action)
    return (nxt, alive * (1.0 - (nxt.done > 0.5))), (nxt.reward, alive)


def masked_mean(values, mask):
    """Mean of `values` where `mask` > 0 (NaN where nothing is), blind to what lies outside."""
    count = jnp.sum(mask)
    total = jnp.sum(jnp.where(mask > 0, values, 0.0))
    return jnp.where(count > 0, total / jnp.maximum(count, 1), jnp.nan)


def episode_metrics(rewards, alive, terminated, q, discount) -> dict:
    """The evaluation metrics of E episodes rolled out for T = episode_length steps.

    Args:
      rewards: [T, E]; alive: [T, E] as in `discounted_returns`; terminated: [E] 1.0 where the
        episode terminated within the T steps; q: [T, E] the learner's value estimate at each
        visited (s, a).
    """
    # jnp.where, not a product: a NaN or Inf after an episode's end must not reach the metrics
    episode_returns = jnp.sum(jnp.where(alive > 0, rewards, 0.0), axis=0)
    true_returns = discounted_returns(rewards, alive, discount)
    mask = untruncated_mask(alive, terminated, discount)
    # the states of terminated episodes at most FALL_WINDOW steps before the terminal one
    length = jnp.sum(alive, axis=0)
    steps = jnp.arange(alive.shape[0])[:, None]
    before_fall = alive * terminated[None, :] * (steps >= length[None, :] - FALL_WINDOW)
    return {"eval/episode_return": jnp.mean(episode_returns),
            "eval/episode_return_std": jnp.std(episode_returns),
            "eval/episode_length": jnp.mean(length),
            "eval/q_estimate": masked_mean(q, mask),
            "eval/true_return": masked_mean(true_returns, mask),
            "eval/q_bias": masked_mean(q - true_returns, mask),
            "eval/q_bias_states": jnp.sum(mask),
            "eval/q_bias_before_fall": masked_mean(q - true_returns, before_fall),
            "eval/terminated_episodes": jnp.sum(terminated)}
