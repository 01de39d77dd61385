"""An optional fused CUDA kernel for the per-state part of KDAC's target (`target_kernel: cuda`).

Eq. 25 needs, for each state, its 1 + n rows of target-critic quantiles sorted, column 0 of them (the
anchor action's sorted quantiles) and the Boltzmann softmax of eq. 27 over rows 1..n per sorted
index. In plain XLA that is a sort kernel writing the whole sorted [2B, 1 + n, N] copy back to memory
and reduction kernels reading it again. `csrc/fused_target.cu` does it in one kernel: each warp sorts
rows in registers into a shared-memory tile, each thread reduces one column of it, and only the two
[2B, N] results are written. Values only: the target is under stop_gradient, so no gradient is defined.
Built with nvcc on first use and registered with XLA (`kdac_jax.kernels.cuda_ffi`).

It equals `losses.sorted_anchor_and_boltzmann` (the default `target_kernel: xla`): sorted values equal
jnp.sort's (a zero comes out as +0.0, a NaN as the canonical NaN), the softmax differs only in the
order of its sums (bench/fused_target.py checks both on the GPU).
"""

import jax
import jax.numpy as jnp

from kdac_jax.algorithms.kdac_settings import FUSED_TARGET_MAX_ROW, FUSED_TARGET_MAX_TILE_BYTES
from kdac_jax.config import ConfigError
from kdac_jax.kernels import cuda_ffi

SOURCE = cuda_ffi.CSRC / "fused_target.cu"
TARGET_NAME = "kdac_fused_target"
FIELD = "target_kernel='cuda'"


def ensure_available() -> None:
    """Checks that this process can run the kernel (a CUDA backend), then builds and registers it.
    Raises ConfigError naming what is missing, before anything is compiled."""
    cuda_ffi.ensure_available(SOURCE, TARGET_NAME, "KdacFusedTarget", FIELD)


def resolve(config) -> str:
    """The target kernel a run uses: config.target_kernel, with auto resolved in this process to cuda
    where the kernel can run (a KL target, one CUDA device, the kernel's sizes, and a build of it:
    cached, or made now with nvcc), else xla."""
    if config.target_kernel != "auto":
        return config.target_kernel
    fits = (config.num_quantiles <= FUSED_TARGET_MAX_ROW and
            4 * (1 + config.mc_samples) * config.num_quantiles <= FUSED_TARGET_MAX_TILE_BYTES)
    one_gpu = (jax.default_backend() == "gpu" and
               (config.num_devices or jax.local_device_count()) == 1)
    if not (config.kl_regularization and fits and one_gpu):
        return "xla"
    try:
        cuda_ffi.build(SOURCE, FIELD)
    except (ConfigError, RuntimeError, OSError):  # no nvcc, or it could not build the kernel here
        return "xla"
    return "cuda"


def sorted_anchor_and_boltzmann(q, eta):
    """The kernel's `losses.sorted_anchor_and_boltzmann`: q [..., 1 + n, N] float32 and a temperature
    (a scalar, or one per state [...]) -> (sorted q[..., 0, :], Boltzmann softmax over rows 1..n per
    sorted index), each [..., N]. Call `ensure_available()` first."""
    rows, width = q.shape[-2:]
    if (q.dtype != jnp.float32 or width > FUSED_TARGET_MAX_ROW or rows < 2
            or 4 * rows * width > FUSED_TARGET_MAX_TILE_BYTES):
        raise ValueError(f"the fused target kernel takes float32 [..., 1 + n, N] with n >= 1, "
                         f"N <= {FUSED_TARGET_MAX_ROW} and 4 (1 + n) N <= {FUSED_TARGET_MAX_TILE_BYTES} "
                         f"bytes, not {q.dtype} {q.shape}")
    eta = jnp.broadcast_to(jnp.asarray(eta, jnp.float32), q.shape[:-2])
    out = jax.ShapeDtypeStruct(q.shape[:-2] + (width,), jnp.float32)
    return jax.ffi.ffi_call(TARGET_NAME, (out, out), vmap_method="broadcast_all")(q, eta)
