"""The Pallas target kernel (`target_mlp: pallas`): in Pallas's interpreter its values against the
Flax critic (paper and odd sizes, ragged tiles, ties, large magnitudes, vmapped agents, the monotone
head, a whole training chunk); its lowering for CUDA, made here on the CPU; its refusals."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kdac_jax.agent import member_hyperparams
from kdac_jax.algorithms import kdac
from kdac_jax.config import ConfigError, RunConfig, make_config
from kdac_jax.kernels import pallas_target
from kdac_jax.networks import QuantileCritic
from kdac_jax.trainer import make_train

from conftest import TraceCounter, random_transitions, tiny_config

TRITON_CALL = "__gpu$xla.gpu.triton"


def critic_and_inputs(states, samples, obs_size, action_size, hidden, outputs, seed=0, matmul="float32"):
    critic = QuantileCritic(outputs, hidden, matmul_dtype=matmul)
    keys = jax.random.split(jax.random.PRNGKey(seed), 3)
    params = critic.init(keys[0], jnp.zeros((1, obs_size)), jnp.zeros((1, action_size)))
    obs = jax.random.normal(keys[1], (states, obs_size))
    actions = jax.random.uniform(keys[2], (states, samples, action_size), minval=-1, maxval=1)
    return critic, params, obs, actions


def flax_pass(critic, params, obs, actions):
    return critic.apply(params, obs[:, None], actions)


def assert_close(got, want, rtol):
    """Equal within rtol of the largest magnitude (the products' summation order differs)."""
    assert got.shape == want.shape and got.dtype == jnp.float32
    np.testing.assert_allclose(got, want, rtol=0, atol=rtol * float(jnp.max(jnp.abs(want))))


@pytest.mark.parametrize("sizes", [
    (6, 51, 27, 8, (256, 256), 200),    # the paper's ant widths: 1 + n = 51 actions, N = 200
    (7, 5, 3, 2, (32, 32), 8),          # ragged: 7 states in tiles of 16, 5 samples padded to 8
    (10, 3, 5, 6, (96, 48), 70),        # layer 0 in chunks of 32; N not a multiple of the column tile
])
def test_float32_kernel_equals_the_flax_critic(sizes):
    critic, params, obs, actions = critic_and_inputs(*sizes)
    got = pallas_target.critic_at_samples(params, obs, actions, "float32", interpret=True)
    assert_close(got, flax_pass(critic, params, obs, actions), 2e-6)


def test_bfloat16_kernel_equals_the_bfloat16_flax_critic():
    """bfloat16 operands, float32 sums: as the Flax critic with matmul_dtype=bfloat16 computes it, up
    to the order of the sums (an activation may then round to the neighbouring bfloat16)."""
    critic, params, obs, actions = critic_and_inputs(6, 51, 27, 8, (256, 256), 200, matmul="bfloat16")
    got = pallas_target.critic_at_samples(params, obs, actions, "bfloat16", interpret=True)
    want = flax_pass(critic, params, obs, actions)
    assert_close(got, want, 2e-3)
    exact = flax_pass(QuantileCritic(200, (256, 256)), params, obs, actions)
    assert float(jnp.max(jnp.abs(got - exact))) > 10 * float(jnp.max(jnp.abs(got - want)))


def test_ties_and_large_magnitudes():
    """Repeated action rows give equal outputs; weights and inputs scaled by 1e3 keep the relative
    error of float32."""
    critic, params, obs, actions = critic_and_inputs(6, 9, 4, 3, (64, 64), 16, seed=1)
    actions = actions.at[:, 4:].set(actions[:, :1])  # rows 4.. repeat row 0
    params = jax.tree.map(lambda x: 1e3 * x, params)
    got = pallas_target.critic_at_samples(params, 1e3 * obs, actions, "float32", interpret=True)
    assert_close(got, flax_pass(critic, params, 1e3 * obs, actions), 2e-6)
    np.testing.assert_array_equal(got[:, 4:], jnp.broadcast_to(got[:, :1], got[:, 4:].shape))


def test_vmapped_agents_each_get_their_own_critic():
    """Seeds and sweeps vmap the agents: each agent's rows through its own parameters."""
    critic = QuantileCritic(8, (32, 32))
    params = jax.vmap(lambda k: critic.init(k, jnp.zeros((1, 3)), jnp.zeros((1, 2))))(
        jax.random.split(jax.random.PRNGKey(2), 3))
    obs = jax.random.normal(jax.random.PRNGKey(3), (3, 6, 3))
    actions = jax.random.uniform(jax.random.PRNGKey(4), (3, 6, 5, 2), minval=-1, maxval=1)
    got = jax.jit(jax.vmap(lambda p, o, a: pallas_target.critic_at_samples(p, o, a, interpret=True)))(
        params, obs, actions)
    for i in range(3):
        one = jax.tree.map(lambda x: x[i], params)
        assert_close(got[i], flax_pass(critic, one, obs[i], actions[i]), 2e-6)


def test_target_pass_of_each_choice_and_head():
    """`kdac.target_critic_pass`: pallas_interpret equals xla for the free and the monotone head."""
    for head in ("free", "monotone"):
        config = make_config({"env": "point_mass", "critic_hidden": [32, 32], "num_quantiles": 12,
                              "quantile_head": head})
        critic, params, obs, actions = critic_and_inputs(8, 5, 2, 2, (32, 32), 12)
        critic = QuantileCritic(12, (32, 32), monotone=head == "monotone")
        xla = kdac.target_critic_pass(config, critic)(params, obs, actions)
        kernel = kdac.target_critic_pass(dataclasses.replace(config, target_mlp="pallas_interpret"),
                                         critic)(params, obs, actions)
        assert_close(kernel, xla, 2e-6)


def test_training_chunk_with_the_kernel_follows_the_xla_chunk():
    """A whole compiled chunk (warmup, acting, every update's target pass through the kernel): the
    same losses and parameters as the XLA chunk up to float rounding, compiled once."""
    results = []
    for target_mlp in ("xla", "pallas_interpret"):
        config = tiny_config(target_mlp=target_mlp, total_steps=2000, log_every=400)
        traces = TraceCounter()
        trainer = make_train(config, traces)
        carry = trainer.warmup(trainer.init(jax.random.PRNGKey(0)))
        for _ in range(2):
            carry, metrics = trainer.train_chunk(carry)
        assert traces["train_chunk"] == 1
        results.append((carry.train_state.critic_params, metrics))
    (xla_params, xla_metrics), (kernel_params, kernel_metrics) = results
    for name in ("training/critic_loss", "training/actor_loss", "training/target_mean"):
        np.testing.assert_allclose(kernel_metrics[name], xla_metrics[name], rtol=1e-4)
    for got, want in zip(jax.tree.leaves(kernel_params), jax.tree.leaves(xla_params)):
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-4)


def lowered_for_cuda(dtype, vmapped=False):
    """The kernel at the paper's ant sizes, exported for CUDA on this CPU: (module text, smem)."""
    _, params, obs, actions = critic_and_inputs(512, 51, 27, 8, (256, 256), 200)
    f = lambda p, o, a: pallas_target.critic_at_samples(p, o, a, dtype)
    if vmapped:
        params, obs, actions = jax.tree.map(lambda x: jnp.stack([x, x]), (params, obs, actions))
        f = jax.vmap(f)
    exported = jax.export.export(jax.jit(f), platforms=["cuda"], disabled_checks=[
        jax.export.DisabledSafetyCheck.custom_call(TRITON_CALL)])(params, obs, actions)
    return exported.mlir_module()


@pytest.mark.parametrize("dtype,vmapped", [("float32", False), ("bfloat16", False), ("float32", True)])
def test_kernel_lowers_for_cuda_at_the_papers_sizes(dtype, vmapped):
    """What a GPU lease would compile: the Triton custom call, one per target pass, and a tile's
    staged operands inside an H100's shared memory."""
    module = lowered_for_cuda(dtype, vmapped)
    assert module.count(f"@{TRITON_CALL}(") == 1
    assert pallas_target.staged_bytes(256, 200, 51, dtype) <= pallas_target.H100_SHARED_MEMORY


def test_staged_bytes_counts_the_heads_operands():
    """The largest stage is the head's: a tile's [rows, H2] activations and one W2 column tile."""
    assert pallas_target.staged_bytes(256, 200, 51, "float32") == 64 * 256 * 4 + 256 * 64 * 4
    assert pallas_target.staged_bytes(256, 200, 51, "bfloat16") == 128 * 256 * 2 + 256 * 64 * 2
    assert pallas_target.staged_bytes(1024, 200, 51, "float32") > pallas_target.H100_SHARED_MEMORY


@pytest.mark.parametrize("overrides,message", [
    ({"target_mlp": "triton"}, "target_mlp='triton' is invalid: must be one of xla, pallas, pallas_interpret"),
    ({"target_mlp": "pallas", "kl_regularization": False},
     "target_mlp='pallas' is invalid: must be xla with kl_regularization false"),
    ({"target_mlp": "pallas", "critic_layer_norm": True},
     "target_mlp='pallas' is invalid: must be xla with critic_layer_norm true"),
    ({"target_mlp": "pallas", "critic_hidden": [64, 64, 64]},
     r"target_mlp='pallas' is invalid: must be xla for critic_hidden=\[64, 64, 64\]"),
    ({"target_mlp": "pallas_interpret", "critic_hidden": [100, 64]},
     r"critic_hidden=\(100, 64\) is invalid: must have a first width <= 64 or a multiple of 16"),
])
def test_settings_the_kernel_cannot_take_are_refused(overrides, message):
    with pytest.raises(ConfigError, match=message):
        make_config({"env": "point_mass", **overrides})


def test_every_width_the_config_accepts_the_kernel_streams():
    """config's rule for critic_hidden[0] and the kernel's chunking agree, width by width."""
    for width in range(1, 600):
        accepted = width <= 64 or width % 16 == 0
        assert (pallas_target.unit_chunk(width) is not None) == accepted, width
        try:
            RunConfig(env="point_mass", critic_hidden=(width, 32), target_mlp="pallas").validate()
        except ConfigError:
            assert not accepted, width
        else:
            assert accepted, width


def test_pallas_is_refused_before_compiling_where_it_cannot_run(monkeypatch):
    config = make_config({"env": "point_mass", "target_mlp": "pallas"})
    if jax.default_backend() != "gpu":
        with pytest.raises(ConfigError, match=r"target_mlp='pallas' is invalid here: it needs a CUDA "
                                              r"GPU and this process's JAX backend is cpu; use xla, or "
                                              "pallas_interpret"):
            kdac.make_learner(config, 3, 1)
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    monkeypatch.setattr(jax, "local_device_count", lambda: 2)
    with pytest.raises(ConfigError, match="target_mlp='pallas' is invalid with num_devices=2"):
        kdac.make_learner(config, 3, 1)
    assert kdac.make_learner(dataclasses.replace(config, num_devices=1), 3, 1).obs_size == 3


def test_the_update_takes_no_gradient_through_the_kernel():
    """The critic loss differentiates only the online critic; the target pass is values only."""
    config = tiny_config(target_mlp="pallas_interpret")
    learner = kdac.make_kdac(config, 2, 2)
    state = learner.init(jax.random.PRNGKey(0), member_hyperparams(config))
    batch = random_transitions(jax.random.PRNGKey(1), config.batch_size, 2, 2)
    grads = jax.jit(jax.grad(lambda p: learner.critic_loss(
        p, state.target_actor_params, state.target_critic_params, batch, jax.random.PRNGKey(2), 1,
        member_hyperparams(config))[0]))(state.critic_params)
    assert all(bool(jnp.all(jnp.isfinite(g))) for g in jax.tree.leaves(grads))
    assert any(float(jnp.max(jnp.abs(g))) > 0 for g in jax.tree.leaves(grads))


@pytest.mark.skipif(jax.default_backend() != "gpu", reason="needs a CUDA GPU")
@pytest.mark.parametrize("dtype", ["float32", "bfloat16"])
def test_compiled_kernel_equals_xla_on_the_gpu(dtype):
    """Triton's build of the kernel at the paper's sizes, against XLA's pass with the same operands."""
    critic, params, obs, actions = critic_and_inputs(512, 51, 27, 8, (256, 256), 200, matmul=dtype)
    got = pallas_target.critic_at_samples(params, obs, actions, dtype)
    want = jax.jit(lambda p, o, a: flax_pass(critic, p, o, a))(params, obs, actions)
    assert_close(got, want, 2e-3)  # TF32 or bfloat16 products on both sides, summed in other orders
