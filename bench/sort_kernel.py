"""The CUDA row sort (`sort_kernel: cuda`) against jnp.sort on the GPU: the same results, then the time.

  python bench/sort_kernel.py --out FILE
Checks, at the update's shapes (the target's 2B(1 + n) rows and the loss's B rows of N quantiles),
on data with ties, signed zeros, infinities and NaNs: the sorted values equal jnp.sort's bit for bit
(signed zeros compare equal: both sorts treat -0.0 and +0.0 as one value), the permutation gathers
them from the input, gradients equal jnp.sort's, and vmap (an agent axis) gives the same rows. Then
the median time of each sort alone over those shapes. Without a CUDA GPU it stops with the reason.
"""

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from common import add_update_shape_arguments, median_seconds, write_results
from kdac_jax.kernels import cuda_sort


def test_inputs(key, rows, width) -> dict:
    keys = jax.random.split(key, 3)
    normal = jax.random.normal(keys[0], (rows, width))
    ties = jnp.round(4 * normal) / 4  # many equal values per row
    special = jnp.array([0.0, -0.0, jnp.inf, -jnp.inf, jnp.nan, -jnp.nan, 1e-40, -1e-40])
    picks = jax.random.randint(keys[1], (rows, width), 0, special.size)
    mixed = jnp.where(jax.random.uniform(keys[2], (rows, width)) < 0.3, special[picks], normal)
    return {"normal": normal, "ties": ties, "special": mixed}


def check(values) -> dict:
    """Agreement of the kernel with jnp.sort on one array."""
    ranked, permutation = jax.jit(cuda_sort.cuda_sort_with_permutation)(values)
    reference = jnp.sort(values, axis=-1)
    same_bits = np.array_equal(np.asarray(ranked).view(np.uint32), np.asarray(reference).view(np.uint32))
    equal = bool(jnp.all((ranked == reference) | (jnp.isnan(ranked) & jnp.isnan(reference))))
    gathered = jnp.take_along_axis(values, permutation, axis=-1)
    is_permutation = bool(jnp.all(jnp.sort(permutation, axis=-1) == jnp.arange(values.shape[-1])))
    cotangent = jax.random.normal(jax.random.PRNGKey(7), values.shape)
    finite = jnp.where(jnp.isfinite(values), values, 0.0)  # gradients on the finite rows' data
    grad = lambda sort: jax.jit(jax.grad(lambda v: jnp.sum(sort(v) * cotangent)))(finite)
    grad_gap = float(jnp.max(jnp.abs(grad(cuda_sort.cuda_sort) - grad(jnp.sort))))
    batched = jax.jit(jax.vmap(cuda_sort.cuda_sort))(values.reshape(4, -1, values.shape[-1]))
    return {"bit_equal": same_bits, "equal": equal, "permutation_valid": is_permutation,
            "gathers_values": bool(jnp.all((gathered == ranked) | jnp.isnan(ranked))),
            "grad_max_gap": grad_gap,
            "vmap_equal": bool(jnp.array_equal(batched.reshape(values.shape), ranked, equal_nan=True))}


def main():
    parser = argparse.ArgumentParser()
    add_update_shape_arguments(parser, "sorts per timed call (a scan)")
    parser.add_argument("--out", default="bench/results/sort_kernel.json")
    args = parser.parse_args()
    t = time.perf_counter()
    cuda_sort.ensure_available()
    build_s = time.perf_counter() - t
    shapes = {"target": (2 * args.batch_size * (1 + args.mc_samples), args.num_quantiles),
              "loss": (args.batch_size, args.num_quantiles)}
    rows = []
    for shape_name, (count, width) in shapes.items():
        inputs = test_inputs(jax.random.PRNGKey(count), count - count % 4, width)
        checks = {name: check(x) for name, x in inputs.items()}
        timing = {}
        for sort_name, sort in (("xla", lambda v: jnp.sort(v, axis=-1, stable=False)),
                                ("cuda", cuda_sort.cuda_sort)):
            # a scan of sorts whose inputs depend on the last output, so none can be skipped
            loop = jax.jit(lambda v, sort=sort: jax.lax.scan(
                lambda c, _: (sort(c + 1e-3 * c[..., ::-1]), None), v, None, length=args.loops)[0])
            timing[f"{sort_name}_us"] = 1e6 * median_seconds(loop, inputs["normal"],
                                                              args.repeats) / args.loops
        row = {"shape": shape_name, "rows": count, "width": width, "build_or_load_s": build_s,
               **timing, "speedup": timing["xla_us"] / timing["cuda_us"],
               **{f"{name}/{k}": v for name, c in checks.items() for k, v in c.items()}}
        rows.append(row)
        print(f"{shape_name:>6} [{count}, {width}]: xla {timing['xla_us']:.1f} us, cuda "
              f"{timing['cuda_us']:.1f} us ({row['speedup']:.2f}x); checks "
              f"{ {n: all(v for k, v in c.items() if k != 'grad_max_gap') for n, c in checks.items()} } "
              f"grad gaps { {n: c['grad_max_gap'] for n, c in checks.items()} }", flush=True)
    write_results(args.out, rows, "sort_kernel")


if __name__ == "__main__":
    main()
