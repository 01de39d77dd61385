"""What an untrained agent scores on an env: the mean undiscounted return and episode length of
uniform random actions and of zero actions, scored as the evaluator scores (until termination or
the time limit), so that docs/RESULTS.md can say what "learns" means there.
  python bench/baseline_return.py --env walker2d --episodes 64
"""

import argparse
import json
import pathlib
import sys

import jax
import jax.numpy as jnp

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))
from kdac_jax.config import make_config  # noqa: E402
from kdac_jax.envs import make_env  # noqa: E402


def baseline(env_name: str, episodes: int, episode_length: int, seed: int = 0) -> dict:
    env = make_env(env_name, make_config({"env": env_name}).backend)
    reset_key, action_key = jax.random.split(jax.random.PRNGKey(seed))

    @jax.jit
    def rollout(random_actions: bool):
        def step(carry, key):
            state, alive, total, length = carry
            shape = (episodes, env.action_size)
            action = jnp.where(random_actions, jax.random.uniform(key, shape, minval=-1, maxval=1),
                               jnp.zeros(shape))
            state = jax.vmap(env.step)(state, action)
            total = total + alive * state.reward
            length = length + alive
            return (state, alive * (1.0 - state.done), total, length), None

        state = jax.vmap(env.reset)(jax.random.split(reset_key, episodes))
        ones = jnp.ones(episodes)
        carry = (state, ones, 0.0 * ones, 0.0 * ones)
        (_, _, total, length), _ = jax.lax.scan(step, carry, jax.random.split(action_key, episode_length))
        return total, length

    result = {"env": env_name, "episodes": episodes, "episode_length": episode_length}
    for name, random_actions in (("random", True), ("zero", False)):
        total, length = rollout(random_actions)
        result[name] = {"return": float(jnp.mean(total)), "return_std": float(jnp.std(total)),
                        "episode_length": float(jnp.mean(length))}
    return result


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--env", default="walker2d")
    parser.add_argument("--episodes", type=int, default=64)
    parser.add_argument("--episode_length", type=int, default=1000)
    args = parser.parse_args()
    print(json.dumps(baseline(args.env, args.episodes, args.episode_length)))


if __name__ == "__main__":
    main()
