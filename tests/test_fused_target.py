"""The fused target kernel (`target_kernel: cuda`): what it must equal, checked against an independent
NumPy reference on awkward data; its refusals and build on the CPU; on a CUDA GPU (skipped elsewhere)
the kernel itself against the XLA path, under vmap, and inside a whole update."""

import ctypes
import dataclasses
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kdac_jax import losses
from kdac_jax.algorithms import kdac
from kdac_jax.kernels import cuda_ffi, fused_target
from kdac_jax.agent import member_hyperparams
from kdac_jax.config import ConfigError, make_config

from conftest import np_boltzmann

ON_GPU = jax.default_backend() == "gpu"


def awkward_quantiles(seed, states, rows, width):
    """[states, rows, width] float32 with ties, signed zeros and large magnitudes (no subnormals:
    XLA flushes them to zero in its compares, so their order among zeros is its own)."""
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(states, rows, width)).astype(np.float32)
    q[::3] = np.round(4 * q[::3]) / 4  # many equal values in a row
    special = np.array([0.0, -0.0, 1e-30, -1e-30, 3e4, -3e4, 1.5, 1.5], np.float32)
    picks = rng.random(q.shape) < 0.2
    q[picks] = special[rng.integers(0, special.size, picks.sum())]
    q[1::5] *= 1e3  # large magnitudes in some states
    return q


def reference_terms(q, eta):
    """Sorted row 0 and the Boltzmann softmax over rows 1.. per sorted index, in float64 NumPy."""
    ranked = np.sort(q.astype(np.float64), axis=-1)
    return ranked[:, 0], np_boltzmann(ranked[:, 1:], eta, axis=1)


@pytest.mark.parametrize("eta", [0.1, 1.0, 20.0])
def test_xla_terms_match_the_numpy_reference(eta):
    """`losses.sorted_anchor_and_boltzmann`, the function the kernel replaces, is eqs. 25 and 27."""
    q = awkward_quantiles(0, 12, 9, 40)
    anchor, boltzmann = losses.sorted_anchor_and_boltzmann(jnp.asarray(q), eta)
    ref_anchor, ref_boltzmann = reference_terms(q, eta)
    np.testing.assert_array_equal(anchor, ref_anchor.astype(np.float32))
    scale = np.abs(q).max(axis=(1, 2))[:, None]
    np.testing.assert_allclose(boltzmann, ref_boltzmann, rtol=0, atol=3e-6 * scale.max())
    assert np.all(np.abs(boltzmann - ref_boltzmann) <= 1e-6 * scale + 1e-30)


def test_target_from_terms_is_kl_regularized_target():
    q_s, q_next = awkward_quantiles(1, 6, 5, 16), awkward_quantiles(2, 6, 5, 16)
    reward, discount = np.linspace(-1, 1, 6).astype(np.float32), np.full(6, 0.99, np.float32)
    anchor_s, b_s = losses.sorted_anchor_and_boltzmann(q_s, 0.7)
    _, b_next = losses.sorted_anchor_and_boltzmann(q_next, 0.7)
    np.testing.assert_array_equal(losses.kl_target_from_terms(anchor_s, b_s, b_next, reward, discount),
                                  losses.kl_regularized_target(q_s, q_next, reward, discount, 0.7))


@pytest.mark.parametrize("fields, message", [
    ({"target_kernel": "triton"}, "target_kernel='triton' is invalid: must be one of auto, xla, cuda"),
    ({"target_kernel": "cuda", "kl_regularization": False},
     "target_kernel='cuda' is invalid: must be xla with kl_regularization false"),
    ({"target_kernel": "cuda", "num_quantiles": 600}, "num_quantiles=600 is invalid: must be <= 512"),
    ({"target_kernel": "cuda", "num_quantiles": 512, "mc_samples": 50},
     r"mc_samples=50 is invalid: must keep 4 \(1 \+ mc_samples\) num_quantiles <= 101376 bytes"),
], ids=["unknown", "no_kl", "row_too_long", "tile_too_large"])
def test_config_refuses_what_the_kernel_cannot_do(fields, message):
    with pytest.raises(ConfigError, match=message):
        make_config({"env": "point_mass", **fields})


@pytest.mark.skipif(ON_GPU, reason="the refusal of a process without a CUDA backend")
def test_kernel_refused_without_a_cuda_gpu():
    config = make_config({"env": "point_mass", "num_quantiles": 8, "mc_samples": 2,
                          "target_kernel": "cuda"})
    with pytest.raises(ConfigError, match=r"target_kernel='cuda' is invalid here: .*backend is cpu; "
                                          r"use target_kernel='xla'"):
        kdac.make_kdac(config, 3, 1)
    assert kdac.make_learner(dataclasses.replace(config, target_kernel="xla"), 3, 1).obs_size == 3


def test_kernel_refused_across_devices(monkeypatch):
    from kdac_jax import api, sharding

    monkeypatch.setattr(sharding, "resolve_num_devices", lambda config: 2)
    config = make_config({"env": "point_mass", "target_kernel": "cuda"})
    with pytest.raises(ConfigError, match="target_kernel='cuda' is invalid with 2 devices"):
        api.check_this_process(config)


@pytest.mark.parametrize("q", [jnp.zeros((2, 3, 513)), jnp.zeros((2, 1, 8)), jnp.zeros((2, 3, 8), jnp.bfloat16),
                               jnp.zeros((2, 200, 200))],
                         ids=["row_too_long", "no_samples", "bfloat16", "tile_too_large"])
def test_kernel_call_refuses_what_it_cannot_compute(q):
    with pytest.raises(ValueError, match=r"takes float32 \[\.\.\., 1 \+ n, N\]"):
        fused_target.sorted_anchor_and_boltzmann(q, 1.0)


@pytest.mark.skipif(shutil.which("nvcc") is None, reason="no nvcc on this machine")
def test_kernel_source_builds_and_exports_its_handler(monkeypatch, tmp_path):
    monkeypatch.setenv("KDAC_JAX_CACHE", str(tmp_path))
    monkeypatch.setenv("KDAC_CUDA_ARCHS", "90")
    path = cuda_ffi.build(fused_target.SOURCE, fused_target.FIELD)
    assert path.parent == tmp_path and ctypes.CDLL(str(path)).KdacFusedTarget
    assert cuda_ffi.build(fused_target.SOURCE, fused_target.FIELD) == path


def assert_kernel_equals_xla(q, eta):
    anchor, boltzmann = jax.jit(fused_target.sorted_anchor_and_boltzmann)(q, eta)
    ref_anchor, ref_boltzmann = jax.jit(losses.sorted_anchor_and_boltzmann)(q, eta)
    np.testing.assert_array_equal(anchor, ref_anchor)  # == (so +0.0 equals -0.0), NaN where NaN
    scale = jnp.max(jnp.abs(q), axis=(-2, -1))[..., None]
    assert bool(jnp.all(jnp.abs(boltzmann - ref_boltzmann) <= 1e-6 * scale))


@pytest.mark.skipif(not ON_GPU, reason="needs a CUDA GPU")
@pytest.mark.parametrize("rows, width", [(51, 200), (3, 7), (11, 32), (5, 33), (2, 512)])
@pytest.mark.parametrize("eta", [0.05, 1.0, 30.0])
def test_kernel_equals_the_xla_path_on_the_gpu(rows, width, eta):
    fused_target.ensure_available()
    assert_kernel_equals_xla(jnp.asarray(awkward_quantiles(rows * width, 64, rows, width)), eta)


@pytest.mark.skipif(not ON_GPU, reason="needs a CUDA GPU")
def test_kernel_vmaps_over_agents_with_their_own_eta():
    fused_target.ensure_available()
    q = jnp.asarray(awkward_quantiles(3, 24, 6, 50)).reshape(3, 8, 6, 50)
    eta = jnp.array([0.1, 1.0, 10.0])
    anchor, boltzmann = jax.jit(jax.vmap(fused_target.sorted_anchor_and_boltzmann))(q, eta)
    for i in range(3):
        ref_anchor, ref_boltzmann = losses.sorted_anchor_and_boltzmann(q[i], eta[i])
        np.testing.assert_array_equal(anchor[i], ref_anchor)
        np.testing.assert_allclose(boltzmann[i], ref_boltzmann, rtol=1e-6, atol=1e-6)


@pytest.mark.skipif(not ON_GPU, reason="needs a CUDA GPU")
def test_update_with_the_kernel_equals_the_xla_update():
    config = make_config({"env": "ant", "batch_size": 64, "mc_samples": 10, "num_quantiles": 50})
    fused = dataclasses.replace(config, target_kernel="cuda")
    batch_key = jax.random.split(jax.random.PRNGKey(0), 4)
    from kdac_jax.replay_buffer import Transition

    batch = Transition(obs=jax.random.normal(batch_key[0], (64, 27)),
                       action=jax.random.uniform(batch_key[1], (64, 8), minval=-1, maxval=1),
                       reward=jax.random.normal(batch_key[2], (64,)),
                       next_obs=jax.random.normal(batch_key[3], (64, 27)), terminated=jnp.zeros(64))
    targets = []
    for cfg in (config, fused):
        lrn = kdac.make_kdac(cfg, 27, 8)
        state = lrn.init(jax.random.PRNGKey(1), member_hyperparams(cfg))
        targets.append(jax.jit(lrn.bellman_target)(state.target_actor_params,
                                                    state.target_critic_params, batch,
                                                    jax.random.PRNGKey(2), member_hyperparams(cfg)))
    np.testing.assert_allclose(targets[1], targets[0], rtol=1e-6, atol=1e-6)


def test_auto_takes_the_kernel_only_where_it_can_run(monkeypatch):
    """target_kernel=auto (the default) is the XLA path on this CPU, for a no-KL run, for sizes the
    kernel refuses, across devices and where the kernel cannot be built; on one CUDA GPU with a
    build of the kernel it is the kernel."""
    config = make_config({"env": "point_mass"})
    assert config.target_kernel == "auto"
    assert fused_target.resolve(dataclasses.replace(config, target_kernel="xla")) == "xla"
    if not ON_GPU:
        assert fused_target.resolve(config) == "xla"
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    monkeypatch.setattr(cuda_ffi, "build", lambda source, field: source)
    assert fused_target.resolve(config) == "cuda"
    assert fused_target.resolve(dataclasses.replace(config, kl_regularization=False)) == "xla"
    assert fused_target.resolve(dataclasses.replace(config, num_quantiles=512, mc_samples=50)) == "xla"
    assert fused_target.resolve(dataclasses.replace(config, num_devices=2)) == "xla"

    def no_nvcc(source, field):
        raise ConfigError("needs nvcc")

    monkeypatch.setattr(cuda_ffi, "build", no_nvcc)
    assert fused_target.resolve(config) == "xla"
