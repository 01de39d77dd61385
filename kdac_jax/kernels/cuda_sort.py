"""An optional CUDA row sort for the critic's quantiles (`sort_kernel: cuda`), called through the XLA FFI.

XLA:GPU sorts rows of a few hundred values with a generic bitonic kernel, one row per block; the
update sorts 2B(1 + n) such rows for the target (eq. 25) and B for the loss (eq. 21), and those sorts
were the largest kernels of an update's GPU profile. `csrc/row_sort.cu` sorts one row per warp with
CUB's warp merge sort and returns the permutation beside the values. It is built with nvcc on first use
and registered with XLA (`kdac_jax.kernels.cuda_ffi`).

The sort is differentiable through its permutation (`make_sort`), as `jnp.sort` is, so the loss's
sort of the online critic's outputs can use it too. It orders values as `jnp.sort` does (-0.0 ties
+0.0, NaN last) and breaks ties by column. The CPU path (`sort_kernel: xla`) stays the default and is
what the GPU bench compares the kernel against (bench/sort_kernel.py); the CPU tests drive `make_sort`
with the same contract in plain XLA.
"""

import jax
import jax.numpy as jnp

from kdac_jax.algorithms.kdac_settings import CUDA_SORT_MAX_ROW
from kdac_jax.kernels import cuda_ffi

SOURCE = cuda_ffi.CSRC / "row_sort.cu"
TARGET_NAME = "kdac_row_sort"
FIELD = "sort_kernel='cuda'"


def ensure_available() -> None:
    """Checks that this process can run the kernel (a CUDA backend), then builds and registers it.
    Raises ConfigError naming what is missing, before anything is compiled."""
    cuda_ffi.ensure_available(SOURCE, TARGET_NAME, "KdacRowSort", FIELD)


def cuda_sort_with_permutation(values):
    """[..., n] float32 -> (ascending values, int32 column of each) through the registered kernel."""
    if values.shape[-1] > CUDA_SORT_MAX_ROW or values.dtype != jnp.float32:
        raise ValueError(f"the CUDA sort takes float32 rows of at most {CUDA_SORT_MAX_ROW} values, "
                         f"not {values.dtype} rows of {values.shape[-1]}")
    out = (jax.ShapeDtypeStruct(values.shape, jnp.float32), jax.ShapeDtypeStruct(values.shape, jnp.int32))
    return jax.ffi.ffi_call(TARGET_NAME, out, vmap_method="broadcast_all")(values)


def make_sort(sort_with_permutation):
    """A differentiable ascending sort along the last axis from a (values, permutation) kernel: the
    tangent of each sorted slot is the tangent of the input it came from, as for `jnp.sort`."""

    @jax.custom_jvp
    def sort(values):
        return sort_with_permutation(values)[0]

    @sort.defjvp
    def _sort_jvp(primals, tangents):
        (values,), (tangent,) = primals, tangents
        ranked, permutation = sort_with_permutation(values)
        return ranked, jnp.take_along_axis(tangent, permutation, axis=-1)

    return sort


cuda_sort = make_sort(cuda_sort_with_permutation)
"""Ascending sort along the last axis on the CUDA kernel; call `ensure_available()` first."""
