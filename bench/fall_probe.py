"""How a checkpoint's deterministic policy ends its episodes: lengths, how many terminated, the mean
|action|, and on a brax env the torso height at each termination (brax ant ends an episode when z
leaves [0.2, 1.0]: z < 0.2 is a fall, z > 1.0 a jump).
  python bench/fall_probe.py RUN_DIR [--step S] [--episodes 16]
"""

import argparse
import json
import pathlib
import sys

import jax
import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))
from kdac_jax.checkpoint import load_policy  # noqa: E402
from kdac_jax.envs import make_env  # noqa: E402


def probe(run_dir, step=None, episodes=16, seed=1) -> dict:
    policy, config = load_policy(run_dir, step)
    env = make_env(config.env, config.backend)
    state = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(seed), episodes))
    env_step = jax.jit(jax.vmap(env.step))
    alive = np.ones(episodes, bool)
    end_z, length, abs_action = np.full(episodes, np.nan), np.zeros(episodes, int), []
    for _ in range(config.episode_length):
        action = policy(state.obs)
        abs_action.append(np.abs(np.asarray(action))[alive].mean())
        state = env_step(state, action)
        done = np.asarray(state.done) > 0.5
        if hasattr(state.pipeline_state, "x"):  # a brax pipeline state: body 0 is the torso
            end_z[alive & done] = np.asarray(state.pipeline_state.x.pos[:, 0, 2])[alive & done]
        length[alive] += 1
        alive &= ~done
        if not alive.any():
            break
    return {"run_dir": str(run_dir), "step": step, "episode_length": length.tolist(),
            "terminated": int((~alive).sum()), "jumps_z_above_1": int((end_z > 1.0).sum()),
            "falls_z_below_0.2": int((end_z < 0.2).sum()), "end_z": [None if np.isnan(z) else round(float(z), 3) for z in end_z],
            "mean_abs_action": float(np.mean(abs_action))}


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("run_dir")
    parser.add_argument("--step", type=int, default=None)
    parser.add_argument("--episodes", type=int, default=16)
    args = parser.parse_args()
    print(json.dumps(probe(args.run_dir, args.step, args.episodes)))


if __name__ == "__main__":
    main()
