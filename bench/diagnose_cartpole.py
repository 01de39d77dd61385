"""The cheap termination check of docs/RESULTS.md: KDAC on `cartpole` (small networks, 8 envs,
update ratio 0.5) with S vmapped seeds in one program, then each seed's deterministic evaluation
return and its actor's action saturation. Uniform random actions score about 28 of 200.
  python bench/diagnose_cartpole.py --seeds 6 --set actor_lr=1e-4 critic_layer_norm=true
"""

import argparse
import json
import pathlib
import sys
import time

import jax
import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))
from common import add_set_argument, set_overrides  # noqa: E402
from kdac_jax.config import make_config  # noqa: E402
from kdac_jax.trainer import initial_key, make_train  # noqa: E402

CARTPOLE = dict(env="cartpole", num_envs=8, total_steps=10_000, warmup_steps=1000, batch_size=64,
                actor_hidden=(64, 64), critic_hidden=(64, 64), num_quantiles=16, mc_samples=8,
                episode_length=200, log_every=1000, eval_every=1000, buffer_size=10_000,
                eval_episodes=16, update_ratio=0.5)


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--seeds", type=int, default=6)
    add_set_argument(parser, "config fields over the cartpole settings")
    args = parser.parse_args()
    fields = set_overrides(args.set)
    overrides = {**CARTPOLE, "num_seeds": args.seeds, **fields}
    if "buffer_size" not in fields:  # the whole run fits, as in the runs of docs/RESULTS.md
        overrides["buffer_size"] = overrides["total_steps"]
    config = make_config(overrides)
    start = time.time()
    trainer = make_train(config)
    carry = trainer.warmup(trainer.init(initial_key(config)))
    while int(np.max(carry.env_steps)) < config.total_steps:
        carry, metrics = trainer.train_chunk(carry)
    result = trainer.evaluate(carry, jax.random.split(jax.random.PRNGKey(9), config.num_seeds))
    print(json.dumps({"set": fields, "env_steps": int(np.max(carry.env_steps)),
                      "returns": [round(float(x), 1) for x in result["eval/episode_return"]],
                      "action_saturation": [round(float(x), 2)
                                            for x in metrics["training/action_saturation"]],
                      "wall_s": round(time.time() - start, 1)}))


if __name__ == "__main__":
    main()
