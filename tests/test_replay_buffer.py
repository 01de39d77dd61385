import jax
import jax.numpy as jnp
import numpy as np

from kdac_jax import replay_buffer
from kdac_jax.replay_buffer import Transition


def batch(start, count, obs_size=3, action_size=2):
    ids = jnp.arange(start, start + count, dtype=jnp.float32)
    return Transition(obs=jnp.tile(ids[:, None], (1, obs_size)),
                      action=jnp.tile(ids[:, None], (1, action_size)), reward=ids,
                      next_obs=jnp.tile(ids[:, None] + 0.5, (1, obs_size)),
                      terminated=(ids % 2 == 0).astype(jnp.float32))


def test_insert_fills_then_wraps_with_modular_index():
    buf = replay_buffer.init_buffer(10, 3, 2)
    insert = jax.jit(replay_buffer.insert)
    buf = insert(buf, batch(0, 4))
    assert int(buf.size) == 4 and int(buf.insert_index) == 4
    buf = insert(buf, batch(4, 4))
    buf = insert(buf, batch(8, 4))  # rows 8, 9 then wraps to 0, 1
    assert int(buf.size) == 10 and int(buf.insert_index) == 2
    np.testing.assert_array_equal(buf.data.reward, [10, 11, 2, 3, 4, 5, 6, 7, 8, 9])
    np.testing.assert_array_equal(buf.data.next_obs[:, 0], buf.data.reward + 0.5)
    np.testing.assert_array_equal(buf.data.terminated, (buf.data.reward % 2 == 0))
    assert buf.capacity == 10 and buf.data.obs.shape == (10, 3)


def test_sample_stays_in_filled_part():
    buf = replay_buffer.insert(replay_buffer.init_buffer(100, 3, 2), batch(1, 7))
    got = replay_buffer.sample(buf, jax.random.PRNGKey(0), 1000)
    assert got.obs.shape == (1000, 3) and got.action.shape == (1000, 2)
    values = np.asarray(got.reward)
    assert set(values.tolist()) == set(range(1, 8))  # all 7 seen, zero rows never
    np.testing.assert_array_equal(got.obs[:, 0], got.reward)  # rows stay consistent


def test_sample_uniform_over_full_buffer():
    buf = replay_buffer.init_buffer(8, 1, 1)
    for start in range(0, 24, 4):
        buf = replay_buffer.insert(buf, batch(start, 4, 1, 1))
    got = np.asarray(replay_buffer.sample(buf, jax.random.PRNGKey(1), 40_000).reward)
    assert set(got.tolist()) == set(range(16, 24))
    counts = np.bincount(got.astype(int) - 16, minlength=8)
    assert np.all(np.abs(counts / 40_000 - 1 / 8) < 0.01), counts


def test_insert_rejects_batch_larger_than_capacity():
    import pytest

    with pytest.raises(ValueError, match="capacity 4"):
        replay_buffer.insert(replay_buffer.init_buffer(4, 3, 2), batch(0, 5))


def test_buffer_bytes_is_what_init_buffer_allocates():
    buf = replay_buffer.init_buffer(37, 5, 3)
    allocated = sum(leaf.nbytes for leaf in jax.tree.leaves(buf.data))
    assert replay_buffer.buffer_bytes(37, 5, 3) == allocated
