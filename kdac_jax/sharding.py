"""Data parallelism over the local devices with JAX's own sharding (GSPMD): the trainer's program is
unchanged; its carry is laid out on a 1-D device mesh, environments and replay rows split along the
mesh axis, networks and optimiser states replicated, and each gradient batch split across devices,
so XLA partitions the work and all-reduces the gradients. Results equal one device's up to the order
of floating-point reductions."""

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from kdac_jax.config import ConfigError

DATA_AXIS = "data"


def resolve_num_devices(config) -> int:
    """The number of devices the run uses (config.num_devices, 0 = all local ones), checked."""
    if config.host_env:  # one agent, on the default device
        return 1
    available = jax.local_device_count()
    count = config.num_devices or available
    if count > available:
        raise ConfigError(f"num_devices={config.num_devices} is invalid: only {available} local "
                          f"device(s) ({jax.devices()[0].platform})")
    if count > 1:
        for field in ("num_envs", "buffer_size", "batch_size"):
            if getattr(config, field) % count:
                raise ConfigError(f"{field}={getattr(config, field)} is invalid: must be a multiple "
                                  f"of the {count} devices used")
        if config.num_members > 1:
            what = f"num_seeds={config.num_seeds}" + (
                f" with sweep={config.sweep!r} ({config.num_members} agents)" if config.is_sweep else "")
            raise ConfigError(f"{what} is invalid with {count} devices: several agents (seeds, "
                              "sweep settings) run on one device (set num_devices=1)")
    return count


def make_mesh(num_devices: int) -> Mesh:
    return Mesh(np.array(jax.local_devices()[:num_devices]), (DATA_AXIS,))


def split_along_devices(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec(DATA_AXIS))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec())


def carry_shardings(carry, mesh: Mesh):
    """Shardings for a TrainingCarry (or its abstract shape): envs and replay rows split across the
    mesh, everything else (networks, optimisers, keys, counters) replicated."""
    copy, split = replicated(mesh), split_along_devices(mesh)
    layout = jax.tree.map(lambda _: copy, carry)
    return layout.replace(
        buffer=layout.buffer.replace(data=jax.tree.map(lambda _: split, carry.buffer.data)),
        env_state=layout.env_state.replace(
            brax_state=jax.tree.map(lambda _: split, carry.env_state.brax_state),
            episode_step=split, episode_return=split))
