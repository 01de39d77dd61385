"""Gradient-update throughput of learner variants side by side in one process: no env and no replay
buffer, just `lax.scan` over fixed random batches at the paper's sizes, so what differs is the update.

  python bench/update_variants.py --base OLD/kdac_jax/algorithms/kdac.py --out FILE
Variants: the current learner in float32, with `target_dtype=bfloat16`, with
`quantile_head=monotone` (no sorts), with `matmul_dtype=bfloat16` (every network product in
bfloat16, float32 accumulation), on a CUDA GPU with `sort_kernel=cuda` and with
`target_kernel=cuda`, and, with --base, an
earlier `kdac.py` (loaded from its file; it must offer `make_kdac` and work with this checkout's
other modules, its `step` taking one agent's hyperparameters as a dict, `agent.member_hyperparams`).
"""

import argparse
import dataclasses
import importlib.util
import pathlib
import statistics
import tempfile
import time

import jax
import jax.numpy as jnp

from common import add_set_argument, set_overrides, timed_compile, write_results
from profile_update import kernel_summary
from kdac_jax.agent import member_hyperparams
from kdac_jax.algorithms import kdac
from kdac_jax.kernels import fused_target
from kdac_jax.config import make_config
from kdac_jax.replay_buffer import Transition


def random_batches(key, count, batch_size, obs_size, action_size) -> Transition:
    keys = jax.random.split(key, 4)
    return Transition(obs=jax.random.normal(keys[0], (count, batch_size, obs_size)),
                      action=jax.random.uniform(keys[1], (count, batch_size, action_size),
                                                minval=-1, maxval=1),
                      reward=jax.random.normal(keys[2], (count, batch_size)),
                      next_obs=jax.random.normal(keys[3], (count, batch_size, obs_size)),
                      terminated=jnp.zeros((count, batch_size)))


def time_updates(learner, batches, num_clipped, hparams, repeats, unroll=1, trace_top=0) -> dict:
    """Median time of one `lax.scan` over `batches`; with `trace_top` > 0 also a traced further scan
    with its GPU kernels summed (`profile_update.kernel_summary`, that many largest kernels)."""
    keys = jax.random.split(jax.random.PRNGKey(1), batches.reward.shape[0])

    def run(state):
        body = lambda s, xs: (learner.step(s, xs[0], xs[1], num_clipped, hparams)[0], None)
        return jax.lax.scan(body, state, (batches, keys), unroll=unroll)[0]

    state = learner.init(jax.random.PRNGKey(0), hparams)
    compiled, compile_s = timed_compile(jax.jit(run), state)
    state = jax.block_until_ready(compiled(state))
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        state = jax.block_until_ready(compiled(state))
        times.append(time.perf_counter() - t)
    seconds = statistics.median(times)
    num_updates = batches.reward.shape[0]
    critic = jax.tree.leaves(state.critic_params)
    row = {"compile_s": compile_s, "updates_per_s": num_updates / seconds,
           "us_per_update": 1e6 * seconds / num_updates,
           "spread": (max(times) - min(times)) / seconds,
           "critic_finite": all(bool(jnp.all(jnp.isfinite(x))) for x in critic),
           "critic_checksum": float(sum(jnp.sum(x) for x in critic))}
    if trace_top:
        trace_dir = pathlib.Path(tempfile.mkdtemp(prefix="kdac_trace_"))
        with jax.profiler.trace(str(trace_dir), create_perfetto_trace=True):
            jax.block_until_ready(compiled(state))
        summary = kernel_summary(next(trace_dir.rglob("perfetto_trace.json.gz")), num_updates,
                                 trace_top)
        row.update({k: v for k, v in summary.items() if k not in ("sample_events", "lanes")})
    return row


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--obs_size", type=int, default=27, help="27 = brax MJX ant")
    parser.add_argument("--action_size", type=int, default=8)
    parser.add_argument("--updates", type=int, default=500, help="updates per timed scan")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--base", default=None, help="an earlier kdac.py to compare with")
    add_set_argument(parser, "config fields (paper settings otherwise), e.g. num_quantiles=8")
    parser.add_argument("--out", default="bench/results/update_variants.json")
    args = parser.parse_args()
    config = make_config({"env": "ant", **set_overrides(args.set)})
    batches = random_batches(jax.random.PRNGKey(2), args.updates, config.batch_size,
                             args.obs_size, args.action_size)
    num_clipped = jnp.int32(int(config.k_start * config.num_quantiles))
    settings = {"current_fp32": config,
                "current_bf16_target": dataclasses.replace(config, target_dtype="bfloat16"),
                "monotone_head": dataclasses.replace(config, quantile_head="monotone"),
                "bf16_matmuls": dataclasses.replace(config, matmul_dtype="bfloat16")}
    if jax.default_backend() == "gpu":
        for name, field in (("cuda_sort", "sort_kernel"), ("fused_target", "target_kernel")):
            settings[name] = dataclasses.replace(config, **{field: "cuda"})
    variants = {name: (c, kdac.make_kdac(c, args.obs_size, args.action_size))
                for name, c in settings.items()}
    if args.base:
        spec = importlib.util.spec_from_file_location("base_learner", args.base)
        base = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(base)
        variants = {"base_fp32": (config, base.make_kdac(config, args.obs_size, args.action_size)),
                    **variants}
    rows = []
    for name, (setting, learner) in variants.items():
        rows.append({"variant": name, "batch_size": config.batch_size,
                     "num_quantiles": config.num_quantiles, "mc_samples": config.mc_samples,
                     "target_kernel": fused_target.resolve(setting),  # auto resolved: which ran
                     **time_updates(learner, batches, num_clipped, member_hyperparams(setting),
                                     args.repeats)})
        print(f"{name:>20}: {rows[-1]['updates_per_s']:8,.0f} updates/s "
              f"({rows[-1]['us_per_update']:.0f} us), compile {rows[-1]['compile_s']:.1f} s, "
              f"spread {rows[-1]['spread']:.1%}", flush=True)
        write_results(args.out, rows, "update_variants")  # after each: a cut run keeps its rows


if __name__ == "__main__":
    main()
