"""Env-only MJX rollout throughput (random actions, fused `lax.scan`): the upper bound on env steps/s.

Uses the same vectorised env step as training (true next obs, fresh auto-reset).
  python bench/env_throughput.py --envs ant,halfcheetah,walker2d --num_envs 64,1024,4096 --out FILE
"""

import argparse
import time

import jax
import jax.numpy as jnp

from common import block, timed_compile, write_results
from kdac_jax.config import RunConfig
from kdac_jax.envs import make_vector_env


def measure(env: str, num_envs: int, steps: int) -> dict:
    venv = make_vector_env(RunConfig(env=env, num_envs=num_envs))

    def rollout(state, key):
        def step(carry, _):
            state, key = carry
            key, action_key = jax.random.split(key)
            action = jax.random.uniform(action_key, (num_envs, venv.action_size), minval=-1, maxval=1)
            state, transition, _ = venv.step(state, action)
            return (state, key), jnp.sum(transition.reward)
        (state, _), rewards = jax.lax.scan(step, (state, key), None, length=steps)
        return state, jnp.sum(rewards)

    state = block(jax.jit(venv.reset)(jax.random.PRNGKey(0)))
    fn, compile_s = timed_compile(jax.jit(rollout), state, jax.random.PRNGKey(1))
    state, _ = block(fn(state, jax.random.PRNGKey(1)))  # warm
    t = time.perf_counter()
    block(fn(state, jax.random.PRNGKey(2)))
    run_s = time.perf_counter() - t
    return {"env": env, "num_envs": num_envs, "steps": steps, "compile_s": compile_s,
            "env_steps_per_s": num_envs * steps / run_s}


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--envs", default="ant,halfcheetah,walker2d")
    parser.add_argument("--num_envs", default="64,1024,4096")
    parser.add_argument("--steps", type=int, default=1000, help="vectorised steps per timed call")
    parser.add_argument("--out", default="bench/results/env_throughput.json")
    args = parser.parse_args()
    rows = []
    for env in args.envs.split(","):
        for num_envs in map(int, args.num_envs.split(",")):
            rows.append(measure(env, num_envs, args.steps))
            print(rows[-1], flush=True)
    write_results(args.out, rows, "env_throughput")


if __name__ == "__main__":
    main()
