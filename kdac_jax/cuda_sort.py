"""An optional CUDA row sort for the critic's quantiles (`sort_kernel: cuda`), called through the XLA FFI.

XLA:GPU sorts rows of a few hundred values with a generic bitonic kernel, one row per block; the
update sorts 2B(1 + n) such rows for the target (eq. 25) and B for the loss (eq. 21), and those sorts
were the largest kernels of an update's GPU profile. `csrc/row_sort.cu` sorts one row per warp with
CUB's warp merge sort and returns the permutation beside the values. It is built with nvcc on first use
(seconds; cached, keyed by the source, the jax version and the architectures) and registered with XLA.

The sort is differentiable through its permutation (`make_sort`), as `jnp.sort` is, so the loss's
sort of the online critic's outputs can use it too. It orders values as `jnp.sort` does (-0.0 ties
+0.0, NaN last) and breaks ties by column. The CPU path (`sort_kernel: xla`) stays the default and is
what the GPU bench compares the kernel against (bench/sort_kernel.py); the CPU tests drive `make_sort`
with the same contract in plain XLA.
"""

import ctypes
import functools
import hashlib
import os
import pathlib
import shutil
import subprocess
import tempfile

import jax
import jax.numpy as jnp

from kdac_jax.config import CUDA_SORT_MAX_ROW, ConfigError

SOURCE = pathlib.Path(__file__).resolve().parent / "csrc" / "row_sort.cu"
TARGET_NAME = "kdac_row_sort"
DEFAULT_ARCHS = ("80", "90")
"""GPU architectures compiled ahead (Ampere, Hopper) plus PTX of the last, which the driver JIT-compiles
for newer ones. KDAC_CUDA_ARCHS (comma-separated, e.g. `90`) overrides them."""


def cache_dir() -> pathlib.Path:
    """Where built libraries live: $KDAC_JAX_CACHE, else ~/.cache/kdac_jax."""
    root = os.environ.get("KDAC_JAX_CACHE") or pathlib.Path.home() / ".cache" / "kdac_jax"
    return pathlib.Path(root)


def find_nvcc() -> str:
    home = os.environ.get("CUDA_HOME")
    in_home = pathlib.Path(home, "bin", "nvcc") if home else None
    nvcc = shutil.which("nvcc") or (str(in_home) if in_home and in_home.exists() else None)
    if nvcc is None:
        raise ConfigError("sort_kernel='cuda' is invalid here: building its kernel needs nvcc (the CUDA "
                          "compiler) on PATH or in $CUDA_HOME/bin; install the CUDA toolkit or use "
                          "sort_kernel='xla'")
    return nvcc


def target_archs() -> tuple[str, ...]:
    return tuple(a for a in os.environ.get("KDAC_CUDA_ARCHS", "").split(",") if a) or DEFAULT_ARCHS


def nvcc_command(nvcc: str, output: pathlib.Path) -> list[str]:
    """The compile line of the kernel library."""
    archs = target_archs()
    gencode = [f"-gencode=arch=compute_{a},code=sm_{a}" for a in archs]
    gencode.append(f"-gencode=arch=compute_{archs[-1]},code=compute_{archs[-1]}")
    return [nvcc, "-O3", "-std=c++17", "-shared", "-Xcompiler", "-fPIC,-Wno-return-type",
            "-diag-suppress", "940,2473", *gencode, f"-I{jax.ffi.include_dir()}", str(SOURCE),
            "-o", str(output)]


def library_path() -> pathlib.Path:
    """Keyed by the source, the jax version (its FFI headers) and the target architectures."""
    key = SOURCE.read_bytes() + f"{jax.__version__} {','.join(target_archs())}".encode()
    digest = hashlib.sha256(key).hexdigest()[:16]
    return cache_dir() / f"librow_sort-{digest}.so"


def build() -> pathlib.Path:
    """The kernel library, compiled now unless a build of this source for this jax exists."""
    path = library_path()
    if path.exists():
        return path
    path.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=path.parent) as tmp:  # built aside, moved in whole
        partial = pathlib.Path(tmp) / path.name
        done = subprocess.run(nvcc_command(find_nvcc(), partial), capture_output=True, text=True)
        if done.returncode != 0:
            raise RuntimeError(f"nvcc failed to build {SOURCE.name} (exit {done.returncode}):\n"
                               f"{done.stderr[-4000:]}")
        os.replace(partial, path)
    return path


@functools.cache
def _register(path: str) -> None:
    library = ctypes.cdll.LoadLibrary(path)
    jax.ffi.register_ffi_target(TARGET_NAME, jax.ffi.pycapsule(library.KdacRowSort), platform="CUDA")


def ensure_available() -> None:
    """Checks that this process can run the kernel (a CUDA backend), then builds and registers it.
    Raises ConfigError naming what is missing, before anything is compiled."""
    backend = jax.default_backend()
    if backend != "gpu":
        raise ConfigError(f"sort_kernel='cuda' is invalid here: it runs on a CUDA GPU and this "
                          f"process's JAX backend is {backend}; use sort_kernel='xla'")
    _register(str(build()))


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
