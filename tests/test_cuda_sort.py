"""The optional CUDA row sort (`sort_kernel: cuda`) on the CPU: its differentiable wrapper, the clear
refusal without a CUDA GPU, and the kernel's build. Its results on the GPU against jnp.sort are
bench/sort_kernel.py's (docs/BENCHMARKS.md)."""

import ctypes
import dataclasses
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kdac_jax import losses
from kdac_jax.algorithms import kdac
from kdac_jax.kernels import cuda_ffi, cuda_sort
from kdac_jax.config import ConfigError, make_config



def xla_sort_with_permutation(values):
    """The kernel's contract in plain XLA: a stable sort carrying the column index."""
    columns = jax.lax.broadcasted_iota(jnp.int32, values.shape, values.ndim - 1)
    return jax.lax.sort((values, columns), dimension=values.ndim - 1, num_keys=1, is_stable=True)


xla_sort = cuda_sort.make_sort(xla_sort_with_permutation)


def awkward_rows():
    """Rows with ties, signed zeros, infinities and NaNs among normal values."""
    normal = jax.random.normal(jax.random.PRNGKey(0), (6, 37))
    special = jnp.array([0.0, -0.0, jnp.inf, -jnp.inf, jnp.nan, 1.5, 1.5])
    picks = jax.random.randint(jax.random.PRNGKey(1), normal.shape, 0, special.size)
    return jnp.where(jax.random.uniform(jax.random.PRNGKey(2), normal.shape) < 0.4, special[picks],
                     normal)


def test_permutation_contract_orders_as_jnp_sort():
    """(values, permutation): the values jnp.sort gives (NaN last, -0.0 tied with +0.0), gathered
    from the input by the permutation, ties in column order."""
    x = awkward_rows()
    ranked, permutation = xla_sort_with_permutation(x)
    np.testing.assert_array_equal(ranked, jnp.sort(x, axis=-1))  # NaNs compare equal here
    np.testing.assert_array_equal(jnp.take_along_axis(x, permutation, axis=-1), ranked)
    np.testing.assert_array_equal(jnp.sort(permutation, axis=-1), jnp.broadcast_to(
        jnp.arange(x.shape[-1]), x.shape))
    tied = (ranked[:, 1:] == ranked[:, :-1]) | (jnp.isnan(ranked[:, 1:]) & jnp.isnan(ranked[:, :-1]))
    assert bool(jnp.any(tied))
    assert bool(jnp.all(jnp.where(tied, permutation[:, 1:] > permutation[:, :-1], True)))


def test_sort_gradient_follows_the_permutation():
    """make_sort's JVP sends each sorted slot's cotangent to the input it came from: the gradient of
    jnp.sort, under jit and vmap, through a leading agent axis."""
    x = jax.random.normal(jax.random.PRNGKey(3), (3, 8, 50))
    cotangent = jax.random.normal(jax.random.PRNGKey(4), x.shape)
    grad = lambda sort: jax.jit(jax.grad(lambda v: jnp.sum(sort(v) ** 2 * cotangent)))(x)
    np.testing.assert_allclose(grad(xla_sort), grad(lambda v: jnp.sort(v, axis=-1)), rtol=1e-6)
    per_agent = jax.vmap(xla_sort)(x)
    np.testing.assert_array_equal(per_agent, jnp.sort(x, axis=-1))
    # the gradient is not the identity's: sorting moved the cotangents
    assert not np.allclose(grad(xla_sort), 2 * x * cotangent)


def assert_losses_with(sort, width: int) -> None:
    """The target and the clipped loss (value and gradient) computed with `sort` equal jnp.sort's."""
    q_s, q_next = jax.random.normal(jax.random.PRNGKey(5), (2, 4, 6, width))
    reward, discount = jnp.ones(4), jnp.full(4, 0.99)
    kl_target = lambda sort: jax.jit(
        lambda: losses.kl_regularized_target(q_s, q_next, reward, discount, 1.0, sort))()
    np.testing.assert_allclose(kl_target(sort), kl_target(losses.sort_quantiles), rtol=1e-6)
    quantiles, target = q_s[:, 0], q_next[:, 0]
    value_grad = lambda sort: jax.jit(jax.value_and_grad(
        lambda q: losses.clipped_quantile_huber_loss(q, target, 2, 1.0, sort)))(quantiles)
    (loss, grad), (ref_loss, ref_grad) = value_grad(sort), value_grad(losses.sort_quantiles)
    np.testing.assert_allclose(loss, ref_loss, rtol=1e-6)
    np.testing.assert_allclose(grad, ref_grad, rtol=1e-6, atol=1e-9)


def test_losses_take_the_sort_they_are_given():
    """The target and the clipped loss computed with the permutation sort equal jnp.sort's."""
    assert_losses_with(xla_sort, 16)


@pytest.mark.skipif(jax.default_backend() == "gpu", reason="the refusal of a process without a CUDA backend")
def test_cuda_kernel_refused_without_a_cuda_gpu():
    """On the CPU, sort_kernel=cuda stops at make_learner (before any compile) with what to use."""
    config = make_config({"env": "point_mass", "num_quantiles": 8, "mc_samples": 2,
                          "sort_kernel": "cuda"})
    with pytest.raises(ConfigError, match=r"sort_kernel='cuda' is invalid here: .*backend is cpu; "
                                          r"use sort_kernel='xla'"):
        kdac.make_kdac(config, 3, 1)
    free = kdac.make_learner(dataclasses.replace(config, sort_kernel="xla"), 3, 1)
    assert kdac.quantile_sort(dataclasses.replace(config, sort_kernel="xla")) is losses.sort_quantiles
    assert free.obs_size == 3


def test_cuda_kernel_refused_across_devices(monkeypatch):
    """The kernel has no partitioning rule, so a run over several devices is refused up front."""
    from kdac_jax import api, sharding

    monkeypatch.setattr(sharding, "resolve_num_devices", lambda config: 2)
    config = make_config({"env": "point_mass", "sort_kernel": "cuda"})
    with pytest.raises(ConfigError, match="sort_kernel='cuda' is invalid with 2 devices"):
        api.check_this_process(config)


@pytest.mark.parametrize("values", [jnp.zeros((2, 513)), jnp.zeros((2, 8), jnp.bfloat16)],
                         ids=["row_too_long", "bfloat16"])
def test_kernel_call_refuses_what_it_cannot_sort(values):
    with pytest.raises(ValueError, match="takes float32 rows of at most 512 values"):
        cuda_sort.cuda_sort_with_permutation(values)


def test_missing_nvcc_is_a_clear_error(monkeypatch, tmp_path):
    monkeypatch.setattr(shutil, "which", lambda name: None)
    monkeypatch.setenv("CUDA_HOME", str(tmp_path))
    with pytest.raises(ConfigError, match="needs nvcc"):
        cuda_ffi.find_nvcc(cuda_sort.FIELD)


def test_compile_line_targets_the_archs_and_the_ffi_headers(monkeypatch, tmp_path):
    monkeypatch.setenv("KDAC_CUDA_ARCHS", "86,90")
    line = cuda_ffi.nvcc_command("nvcc", cuda_sort.SOURCE, tmp_path / "lib.so")
    assert "-gencode=arch=compute_86,code=sm_86" in line and "-gencode=arch=compute_90,code=compute_90" in line
    assert f"-I{jax.ffi.include_dir()}" in line and str(cuda_sort.SOURCE) in line
    assert line[-2:] == ["-o", str(tmp_path / "lib.so")]
    # a build for other architectures is another library, never a stale cache hit
    other = cuda_ffi.library_path(cuda_sort.SOURCE)
    monkeypatch.setenv("KDAC_CUDA_ARCHS", "90")
    assert cuda_ffi.library_path(cuda_sort.SOURCE) != other


@pytest.mark.skipif(shutil.which("nvcc") is None, reason="no nvcc on this machine")
def test_kernel_source_builds_and_exports_its_handler(monkeypatch, tmp_path):
    """The .cu compiles against this jax's FFI headers into a library exporting the handler that
    `ensure_available` registers; a second build finds it cached."""
    monkeypatch.setenv("KDAC_JAX_CACHE", str(tmp_path))
    monkeypatch.setenv("KDAC_CUDA_ARCHS", "90")
    path = cuda_ffi.build(cuda_sort.SOURCE, cuda_sort.FIELD)
    assert path.parent == tmp_path and ctypes.CDLL(str(path)).KdacRowSort
    assert cuda_ffi.build(cuda_sort.SOURCE, cuda_sort.FIELD) == path
    assert [p.name for p in tmp_path.iterdir()] == [path.name]
