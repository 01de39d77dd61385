import os
import sys
import warnings

sys.path.insert(0, os.path.dirname(__file__))
warnings.filterwarnings("ignore", message="Some donated buffers were not usable")

from kdac_jax.config import KDACConfig  # noqa: E402

TINY = dict(env="point_mass", num_envs=4, total_steps=4000, episode_length=50,
            actor_hidden=(32, 32), critic_hidden=(32, 32), num_quantiles=8, mc_samples=4,
            batch_size=32, warmup_steps=200, buffer_size=4000, update_ratio=0.5,
            log_every=200, eval_every=1000, eval_episodes=4)


def tiny_config(**overrides) -> KDACConfig:
    """Tiny sizes that compile and run in seconds on a CPU."""
    return KDACConfig(**{**TINY, **overrides}).validate()
