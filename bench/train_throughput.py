"""Training throughput of our trainer's algorithms side by side with Brax's own SAC, same env /
num_envs / batch / update ratio.

  python bench/train_throughput.py --env ant --num_envs 64 --updates_per_env_step 64 --out FILE
  python bench/train_throughput.py --algos kdac,ddpg,td3,sac,tqc,sdpg,brax_sac --out FILE   # the paper's Fig. 6
Reports env steps/s and gradient updates/s in steady state (compile excluded, timed separately),
the time per 1e6 env steps, each one's time as a ratio to KDAC's (where KDAC is among them) and
peak GPU memory. Brax SAC numbers are its own `training/sps` of an epoch after the compiling one.
"""

import argparse
import time

import jax.numpy as jnp

from common import (add_set_argument, block, compiled_chunk, peak_memory_bytes, set_overrides,
                    shim_device_put_replicated, steady_chunks, write_results)
from kdac_jax.config import foreign_fields, make_config
from kdac_jax.trainer import initial_key, make_train


def ours(args, algorithm: str) -> dict:
    overrides = dict(algorithm=algorithm, env=args.env, num_envs=args.num_envs, total_steps=100_000_000,
                     update_ratio=args.updates_per_env_step / args.num_envs,
                     batch_size=args.batch_size, num_quantiles=args.num_quantiles,
                     mc_samples=args.mc_samples, warmup_steps=args.warmup_steps,
                     log_every=args.chunk_env_steps * args.num_envs, num_devices=args.num_devices,
                     num_seeds=args.num_seeds, sweep=args.sweep)
    # the script's KDAC sizes go to the algorithms that read them; --set goes to every algorithm
    overrides = {k: v for k, v in overrides.items() if k not in foreign_fields(algorithm)}
    config = make_config({**overrides, **set_overrides(args.set)})
    t = time.perf_counter()
    trainer = make_train(config)
    carry = block(trainer.warmup(trainer.init(initial_key(config))))
    warmup_s = time.perf_counter() - t
    chunk, compile_s = compiled_chunk(trainer, carry)
    carry, metrics, chunks, run_s = steady_chunks(chunk, carry, args.seconds)
    vec_steps = chunks * config.chunk_env_steps * config.num_members  # of all agents together
    return {"algo": algorithm, "env": args.env, "num_envs": args.num_envs, "num_devices": args.num_devices,
            "agents": config.num_members, "num_seeds": args.num_seeds, "sweep": args.sweep,
            "updates_per_env_step": config.updates_per_env_step, "batch_size": args.batch_size,
            "num_quantiles": args.num_quantiles, "mc_samples": args.mc_samples, "set": args.set,
            "compile_s": compile_s, "warmup_and_setup_s": warmup_s,
            "env_steps_per_s": vec_steps * args.num_envs / run_s,
            "updates_per_s": vec_steps * config.updates_per_env_step / run_s,
            "updates_per_s_per_agent": vec_steps * config.updates_per_env_step / run_s / config.num_members,
            "critic_loss_finite": bool(jnp.all(jnp.isfinite(metrics["training/critic_loss"]))),
            "peak_memory_bytes": peak_memory_bytes()}


def brax_sac(args) -> dict:
    from brax import envs
    from brax.training.agents.sac import train as sac

    shim_device_put_replicated()
    epoch_env_steps = args.sac_epoch_vec_steps * args.num_envs
    reports = []
    t = time.perf_counter()
    sac.train(environment=envs.get_environment(args.env, backend="mjx"),
              num_timesteps=args.warmup_steps + 2 * epoch_env_steps, episode_length=1000,
              num_envs=args.num_envs, num_eval_envs=16, learning_rate=3e-4, discounting=0.99,
              batch_size=args.batch_size, num_evals=3, min_replay_size=args.warmup_steps,
              max_replay_size=1_000_000, grad_updates_per_step=args.updates_per_env_step,
              deterministic_eval=True, seed=0,
              progress_fn=lambda step, m: reports.append((step, dict(m))))
    wall_s = time.perf_counter() - t
    sps = [float(m["training/sps"]) for _, m in reports if "training/sps" in m]
    steady = sps[-1]
    return {"algo": "brax_sac", "env": args.env, "num_envs": args.num_envs,
            "updates_per_env_step": args.updates_per_env_step, "batch_size": args.batch_size,
            "env_steps_per_s": steady,
            "updates_per_s": steady / args.num_envs * args.updates_per_env_step,
            "first_epoch_sps_with_compile": sps[0], "wall_s_total": wall_s,
            "peak_memory_bytes": peak_memory_bytes()}


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--env", default="ant")
    parser.add_argument("--num_envs", type=int, default=64)
    parser.add_argument("--updates_per_env_step", type=int, default=64,
                        help="gradient updates per vectorised env step (num_envs = 1 per transition)")
    parser.add_argument("--batch_size", type=int, default=256)
    parser.add_argument("--num_quantiles", type=int, default=200)
    parser.add_argument("--mc_samples", type=int, default=50)
    parser.add_argument("--warmup_steps", type=int, default=10_000)
    parser.add_argument("--chunk_env_steps", type=int, default=50, help="vectorised steps per chunk")
    parser.add_argument("--seconds", type=float, default=20.0, help="steady-state timing budget")
    parser.add_argument("--sac_epoch_vec_steps", type=int, default=200)
    parser.add_argument("--num_devices", type=int, default=1, help="devices KDAC shards across")
    parser.add_argument("--num_seeds", type=int, default=1, help="agents (seeds) vmapped in one program")
    parser.add_argument("--sweep", default="", help="sweep settings, crossed with the seeds (train.py's --sweep)")
    parser.add_argument("--algos", default="kdac,brax_sac",
                        help="comma-separated: brax_sac and our trainer's algorithms (kdac, ddpg, td3, sac, tqc)")
    add_set_argument(parser, "further config fields of our trainer, e.g. quantile_head=monotone")
    parser.add_argument("--out", default="bench/results/train_throughput.json")
    args = parser.parse_args()
    rows = []
    for algo in args.algos.split(","):
        rows.append(brax_sac(args) if algo == "brax_sac" else ours(args, algo))
        rows[-1]["seconds_per_1e6_env_steps"] = 1e6 / rows[-1]["env_steps_per_s"]
        kdac = next((r for r in rows if r["algo"] == "kdac"), None)
        for row in rows if kdac else []:  # as the paper's Fig. 6: each one's time against KDAC's
            row["time_over_kdac"] = kdac["env_steps_per_s"] / row["env_steps_per_s"]
        write_results(args.out, rows, "train_throughput")  # after each algo: a time limit keeps the first


if __name__ == "__main__":
    main()
