"""A row sort as a bitonic sorting network of elementwise compare-and-exchange steps
(`sort_kernel: network`, what `auto` picks on a CPU).

XLA:CPU sorts each row with a comparison sort that calls a compiled comparator per comparison;
the KDAC update sorts 2B(1 + n) rows of N quantiles for its target (eq. 25) and B for its loss
(eq. 21), and on a CPU those sorts were the largest part of an update. A bitonic network sorts a row
of N padded to the next power of two P in log2(P)(log2(P) + 1) / 2 steps; each step pairs
every column with a fixed partner by reshaping the row into halves and exchanges the pairs with
elementwise selects over the whole array, which XLA:CPU vectorises (docs/BENCHMARKS.md has the
speed).

The result is jnp.sort's, value for value: -0.0 ties +0.0, NaN sorts last (so the NaN padding
fills the last P - N columns, after the row's own NaNs). Each step only moves values, so the
gradient of a sorted slot is the gradient of the input it came from, as for `jnp.sort` (JAX
differentiates the selects). Downstream arithmetic that XLA fuses with the network can round
differently from the same arithmetic after XLA's sort, so a run with one sort is not bit for bit
a run with the other.
"""

import jax.numpy as jnp


def _exchange(lower, upper):
    """One compare-and-exchange of two equal-shape halves: (the lower, the upper) of each pair in
    jnp.sort's order (NaN after every number)."""
    swap = (lower > upper) | (jnp.isnan(lower) & ~jnp.isnan(upper))
    return jnp.where(swap, upper, lower), jnp.where(swap, lower, upper)


def network_sort(values):
    """Ascending along the last axis, as `jnp.sort(values, axis=-1)`, for float rows of any length.

    For each block size k = 2, 4, ..., P: column i of each block of k against its mirror k - 1 - i,
    then, for j = k / 4, ..., 1, column i against i + j within blocks of 2j (half-cleaners). Each
    step is a reshape into pairs of halves, one exchange and the reverse reshape: no gather."""
    width = values.shape[-1]
    padded = 1 << max(width - 1, 0).bit_length()
    lead = values.shape[:-1]
    x = values
    if padded > width:
        x = jnp.concatenate([x, jnp.full((*lead, padded - width), jnp.nan, x.dtype)], axis=-1)
    k = 2
    while k <= padded:
        halves = x.reshape(*lead, padded // k, 2, k // 2)
        lower, upper = _exchange(halves[..., 0, :], jnp.flip(halves[..., 1, :], -1))
        x = jnp.stack([lower, jnp.flip(upper, -1)], axis=-2).reshape(*lead, padded)
        j = k // 4
        while j >= 1:
            halves = x.reshape(*lead, padded // (2 * j), 2, j)
            x = jnp.stack(_exchange(halves[..., 0, :], halves[..., 1, :]), axis=-2).reshape(*lead, padded)
            j //= 2
        k *= 2
    return x[..., :width]

