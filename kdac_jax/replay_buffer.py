"""Device-resident uniform replay buffer as a pure pytree.

Inserts scatter into a fixed-capacity array at a wrapping (modular) index, so once the buffer is full
the oldest transitions are overwritten in place: no shifting or copying of the whole buffer.
"""

import chex
import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class Transition:
    """One (s, a, r, s', terminated) tuple per leading index. `next_obs` is the true next
    observation, never an auto-reset one; `terminated` is 1.0 only for a true terminal state."""

    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    next_obs: jax.Array
    terminated: jax.Array


@struct.dataclass
class ReplayBuffer:
    data: Transition
    insert_index: jax.Array
    size: jax.Array

    @property
    def capacity(self) -> int:
        return self.data.reward.shape[0]


def init_buffer(capacity: int, obs_size: int, action_size: int) -> ReplayBuffer:
    """An empty buffer holding up to `capacity` transitions."""
    zeros = lambda *shape: jnp.zeros((capacity, *shape), jnp.float32)
    data = Transition(obs=zeros(obs_size), action=zeros(action_size), reward=zeros(),
                      next_obs=zeros(obs_size), terminated=zeros())
    return ReplayBuffer(data=data, insert_index=jnp.zeros((), jnp.int32), size=jnp.zeros((), jnp.int32))


def buffer_bytes(capacity: int, obs_size: int, action_size: int) -> int:
    """Bytes of the arrays `init_buffer(capacity, obs_size, action_size)` allocates (float32 obs,
    action, reward, next_obs, terminated)."""
    return 4 * capacity * (2 * obs_size + action_size + 2)


def insert(buffer: ReplayBuffer, batch: Transition) -> ReplayBuffer:
    """Writes a batch of transitions (leading axis = count <= capacity) at the wrapping index."""
    count = batch.reward.shape[0]
    chex.assert_tree_shape_prefix(batch, (count,))
    if count > buffer.capacity:
        raise ValueError(f"cannot insert {count} transitions into a buffer of capacity {buffer.capacity}")
    rows = (buffer.insert_index + jnp.arange(count)) % buffer.capacity
    data = jax.tree.map(lambda store, new: store.at[rows].set(new.astype(store.dtype)), buffer.data, batch)
    return ReplayBuffer(data=data,
                        insert_index=(buffer.insert_index + count) % buffer.capacity,
                        size=jnp.minimum(buffer.size + count, buffer.capacity))


def sample(buffer: ReplayBuffer, key, batch_size: int) -> Transition:
    """`batch_size` transitions drawn uniformly, with replacement, from the filled part."""
    rows = jax.random.randint(key, (batch_size,), 0, jnp.maximum(buffer.size, 1))
    return jax.tree.map(lambda store: store[rows], buffer.data)
