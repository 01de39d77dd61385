"""Data-parallel training over 2 (forced) CPU devices equals the single-device run up to reduction
order; the layout is really split and survives a checkpoint; bad device settings are clear errors."""

import os
import pathlib
import subprocess
import sys

import pytest

from kdac_jax.config import ConfigError
from kdac_jax.sharding import resolve_num_devices

from conftest import tiny_config

SCRIPT = r"""
import jax, numpy as np
from conftest import TraceCounter, tiny_config
from kdac_jax.trainer import initial_key, make_train
assert jax.local_device_count() == 2, jax.devices()
results = {}
for devices in (1, 2):
    config = tiny_config(num_devices=devices, num_envs=4, batch_size=32, buffer_size=4000)
    traces = TraceCounter()
    trainer = make_train(config, traces)
    carry = trainer.warmup(trainer.init(initial_key(config)))
    for _ in range(3):
        carry, metrics = trainer.train_chunk(carry)
    assert traces["train_chunk"] == 1
    results[devices] = (jax.device_get(carry), jax.device_get(metrics), carry)
(one, m1, _), (two, m2, sharded) = results[1], results[2]
obs = sharded.buffer.data.obs
assert len(obs.sharding.device_set) == 2, obs.sharding
assert obs.addressable_shards[0].data.shape == (2000, 2), obs.addressable_shards[0].data.shape
assert len(sharded.train_state.critic_params["params"]["Dense_0"]["kernel"].sharding.device_set) == 2
np.testing.assert_array_equal(one.buffer.data.action[:200], two.buffer.data.action[:200])  # warmup
np.testing.assert_allclose(one.buffer.data.action[:800], two.buffer.data.action[:800], atol=1e-5)
jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=2e-3, atol=2e-5),
             one.train_state.critic_params, two.train_state.critic_params)
jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=2e-3, atol=2e-5),
             one.train_state.actor_params, two.train_state.actor_params)
np.testing.assert_allclose(m1["training/critic_loss"], m2["training/critic_loss"], rtol=1e-3)
import tempfile
from kdac_jax import checkpoint
with tempfile.TemporaryDirectory() as run_dir:
    saver = checkpoint.Checkpointer(run_dir, config)
    saver.save(sharded)
    saver.close()
    restored = checkpoint.restore(run_dir, trainer.init(initial_key(config)), config)
    assert len(restored.buffer.data.obs.sharding.device_set) == 2
    jax.tree.map(np.testing.assert_array_equal, jax.device_get(restored), two)
print("SHARDED-OK")
"""


def test_two_devices_match_one_device():
    tests_dir = pathlib.Path(__file__).parent
    env = {**os.environ, "XLA_FLAGS": f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=2",
           "PYTHONPATH": str(tests_dir.parent)}
    proc = subprocess.run([sys.executable, "-c", SCRIPT], cwd=tests_dir, env=env, capture_output=True,
                          text=True, timeout=600)
    assert "SHARDED-OK" in proc.stdout, proc.stderr[-4000:]


def test_device_settings_are_checked_before_compiling():
    with pytest.raises(ConfigError, match="num_devices=4 is invalid: only 1 local device"):
        resolve_num_devices(tiny_config(num_devices=4))
    assert resolve_num_devices(tiny_config(num_devices=0)) == 1
    with pytest.raises(ConfigError, match="num_devices=-1 is invalid"):
        tiny_config(num_devices=-1)
