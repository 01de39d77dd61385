"""What an untrained agent scores on an env: the mean undiscounted return and episode length of
uniform random actions and of zero actions, scored as the evaluator scores (until termination or
the time limit; `kdac_jax.evaluation.make_action_baseline`), so that docs/RESULTS.md can say what
"learns" means there.
  python bench/baseline_return.py --env walker2d --episodes 64
"""

import argparse
import dataclasses
import json
import pathlib
import sys

import jax
import jax.numpy as jnp

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))
from kdac_jax.config import make_config  # noqa: E402
from kdac_jax.envs import make_vector_env  # noqa: E402
from kdac_jax.evaluation import make_action_baseline  # noqa: E402


def baseline(env_name: str, episodes: int, episode_length: int, seed: int = 0) -> dict:
    config = dataclasses.replace(make_config({"env": env_name}), num_envs=episodes,
                                 episode_length=episode_length)  # the env's fields alone are read
    rollout = jax.jit(make_action_baseline(make_vector_env(config)))
    result = {"env": env_name, "episodes": episodes, "episode_length": episode_length}
    for name, random_actions in (("random", True), ("zero", False)):
        total, length = rollout(jax.random.PRNGKey(seed), random_actions)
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
