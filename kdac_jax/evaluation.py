"""Deterministic evaluation: several full episodes in parallel, each scored until it first ends."""

import jax
import jax.numpy as jnp

from kdac_jax.envs import VectorEnv


def make_evaluator(venv: VectorEnv, policy):
    """Returns pure `evaluate(actor_params, key) -> metrics` over venv.num_envs episodes.

    Each episode runs from a fresh reset for at most venv.episode_length steps with the deterministic
    policy; rewards count until the episode terminates.
    """

    def evaluate(actor_params, key):
        state = venv.reset(key).brax_state

        def step(carry, _):
            brax_state, alive, total, length = carry
            action = policy(actor_params, brax_state.obs)
            nxt = jax.vmap(venv.env.step)(brax_state, action)
            total = total + alive * nxt.reward
            length = length + alive
            alive = alive * (1.0 - (nxt.done > 0.5))
            return (nxt, alive, total, length), None

        ones, zeros = jnp.ones((venv.num_envs,)), jnp.zeros((venv.num_envs,))
        (_, _, returns, lengths), _ = jax.lax.scan(
            step, (state, ones, zeros, zeros), None, length=venv.episode_length)
        return {"eval/episode_return": jnp.mean(returns),
                "eval/episode_return_std": jnp.std(returns),
                "eval/episode_length": jnp.mean(lengths)}

    return evaluate
