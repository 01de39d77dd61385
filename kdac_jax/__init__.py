"""kdac-jax: KDAC (KL-divergence regularised Distributional Actor-Critic) in JAX on MJX physics.

The Python API (`kdac_jax.api`): `kdac_jax.train(config, run_dir=None, resume=False,
progress_fn=None)`, `kdac_jax.load_policy(run_dir)`, `kdac_jax.make_config(overrides)`.
Start reading with `losses` (the paper's equations), `learner` (one gradient step) and `trainer`
(`make_train`, the fused loop).
"""

from kdac_jax.api import load_policy, make_config, train

__all__ = ["load_policy", "make_config", "train"]
