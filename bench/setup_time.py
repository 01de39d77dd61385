"""Setup time of a paper-sized run: make_train, init, then the warmup, train-chunk and evaluation
programs compiled one after another (`--mode seq`) or in three threads (`--mode par`).

  python bench/setup_time.py --mode par --out FILE
Run each mode in its own process (a second compile in one process may hit JAX's in-memory caches).
"""

import argparse
import concurrent.futures
import time

import jax

from common import add_set_argument, set_overrides, write_results
from kdac_jax.config import make_config
from kdac_jax.trainer import abstract_like, initial_key, make_train


def timed(job):
    t = time.perf_counter()
    job()
    return time.perf_counter() - t


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--mode", choices=("seq", "par"), required=True)
    parser.add_argument("--env", default="ant")
    parser.add_argument("--num_envs", type=int, default=64)
    add_set_argument(parser, "further config fields (paper settings otherwise)")
    parser.add_argument("--out", default="bench/results/setup_time.json")
    args = parser.parse_args()
    config = make_config(dict(env=args.env, num_envs=args.num_envs,
                              **set_overrides(args.set)))
    t = time.perf_counter()
    trainer = make_train(config)
    make_train_s = time.perf_counter() - t
    t = time.perf_counter()
    carry = jax.block_until_ready(trainer.init(initial_key(config)))
    init_s = time.perf_counter() - t
    shapes = abstract_like(carry)
    key = jax.random.PRNGKey(1)
    jobs = {"warmup": lambda: trainer.warmup.lower(shapes).compile(),
            "train_chunk": lambda: trainer.compile_chunk(shapes),
            "evaluate": lambda: trainer.compile_evaluate(shapes, key)}
    t = time.perf_counter()
    if args.mode == "seq":
        each = {name: timed(job) for name, job in jobs.items()}
    else:
        with concurrent.futures.ThreadPoolExecutor(len(jobs)) as pool:
            futures = {name: pool.submit(timed, job) for name, job in jobs.items()}
            each = {name: f.result() for name, f in futures.items()}
    row = {"mode": args.mode, "env": args.env, "num_envs": args.num_envs, "make_train_s": make_train_s,
           "init_s": init_s, "compile_wall_s": time.perf_counter() - t,
           **{f"{name}_compile_s": s for name, s in each.items()}}
    print(f"{args.mode}: make_train {make_train_s:.1f} s, init {init_s:.1f} s, the three compiles "
          f"{row['compile_wall_s']:.1f} s wall (" + ", ".join(f"{k} {v:.1f}" for k, v in each.items())
          + ")", flush=True)
    write_results(args.out, [row], "setup_time")


if __name__ == "__main__":
    main()
