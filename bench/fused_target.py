"""The fused target kernel (`target_kernel: cuda`) against the XLA path on the GPU: the same results,
then the time of each.

  python bench/fused_target.py --out FILE
At the update's shape (the target critic's [2B, 1 + n, N] pass) on data with ties, signed zeros and
large magnitudes, for several temperatures: the sorted anchor rows equal XLA's (==), the Boltzmann
terms and the whole eq.-25 target are within 1e-6 of XLA's relative to the largest |q| of the state,
and vmap over an agent axis (each agent its own eta) gives the same. Then the median time of each
path from the critic's output to the [B, N] target. Without a CUDA GPU it stops with the reason.
"""

import argparse
import pathlib
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from common import add_update_shape_arguments, median_seconds, write_results
from kdac_jax import losses
from kdac_jax.algorithms import kdac
from kdac_jax.kernels import fused_target
from kdac_jax.config import make_config

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent / "tests"))
from test_fused_target import awkward_quantiles  # noqa: E402  (the tests' awkward data)


def target_path(target_kernel: str):
    """The learner's own eq.-25 target from the critic's pass ([2B, 1 + n, N] -> [B, N]) for one
    target kernel (`kdac.kl_target_from_pass`)."""
    config = make_config({"env": "ant", "target_kernel": target_kernel})
    return kdac.kl_target_from_pass(config, losses.sort_quantiles)


def check(q, reward, discount, eta) -> dict:
    anchor, boltzmann = jax.jit(fused_target.sorted_anchor_and_boltzmann)(q, eta)
    ref_anchor, ref_boltzmann = jax.jit(losses.sorted_anchor_and_boltzmann)(q, eta)
    scale = jnp.max(jnp.abs(q), axis=(-2, -1))[:, None]
    target, ref_target = (jax.jit(target_path(k))(q, reward, discount, eta) for k in ("cuda", "xla"))
    half = q.shape[0] // 2
    target_scale = jnp.maximum(scale[:half], scale[half:]) + 1.0
    agents = q.reshape(4, -1, *q.shape[1:])
    etas = jnp.array([0.1, 1.0, 5.0, 30.0])
    v_anchor, v_boltzmann = jax.jit(jax.vmap(fused_target.sorted_anchor_and_boltzmann))(agents, etas)
    v_ok = all(bool(jnp.all(v_anchor[i] == losses.sorted_anchor_and_boltzmann(agents[i], etas[i])[0]))
               and bool(jnp.all(jnp.abs(v_boltzmann[i] - losses.sorted_anchor_and_boltzmann(
                   agents[i], etas[i])[1]) <= 1e-6 * scale.reshape(4, -1, 1)[i]))
               for i in range(4))
    anchor_bits = np.asarray(anchor).view(np.uint32) == np.asarray(ref_anchor).view(np.uint32)
    return {"anchor_equal": bool(jnp.all(anchor == ref_anchor)),
            "anchor_bit_equal_share": float(anchor_bits.mean()),
            "boltzmann_max_rel_gap": float(jnp.max(jnp.abs(boltzmann - ref_boltzmann) / scale)),
            "target_max_rel_gap": float(jnp.max(jnp.abs(target - ref_target) / target_scale)),
            "vmap_equal": v_ok}


def main():
    parser = argparse.ArgumentParser()
    add_update_shape_arguments(parser, "targets per timed call (a scan)")
    parser.add_argument("--out", default="bench/results/fused_target.json")
    args = parser.parse_args()
    t = time.perf_counter()
    fused_target.ensure_available()
    build_s = time.perf_counter() - t
    states, rows, width = 2 * args.batch_size, 1 + args.mc_samples, args.num_quantiles
    q = jnp.asarray(awkward_quantiles(0, states, rows, width))
    reward = jnp.linspace(-1.0, 1.0, args.batch_size)
    discount = jnp.where(jnp.arange(args.batch_size) % 7 == 0, 0.0, 0.99)
    checks = {f"eta={eta}": check(q, reward, discount, eta) for eta in (0.05, 1.0, 30.0)}
    timing = {}
    normal = jax.random.normal(jax.random.PRNGKey(0), (states, rows, width))
    for name, path in (("xla", target_path("xla")), ("fused", target_path("cuda"))):
        # a scan of targets whose input depends on the last output, so none can be skipped
        loop = jax.jit(lambda x, path=path: jax.lax.scan(
            lambda c, _: (c + 1e-3 * jnp.tile(path(c, reward, discount, 1.0), (2, 1))[:, None], None),
            x, None, length=args.loops)[0])
        timing[f"{name}_us"] = 1e6 * median_seconds(loop, normal, args.repeats) / args.loops
    row = {"states": states, "rows_per_state": rows, "width": width, "build_or_load_s": build_s,
           **timing, "speedup": timing["xla_us"] / timing["fused_us"],
           **{f"{name}/{k}": v for name, c in checks.items() for k, v in c.items()}}
    print(f"[{states}, {rows}, {width}] -> target: xla {timing['xla_us']:.1f} us, fused "
          f"{timing['fused_us']:.1f} us ({row['speedup']:.2f}x); checks {checks}", flush=True)
    write_results(args.out, [row], "fused_target")


if __name__ == "__main__":
    main()
