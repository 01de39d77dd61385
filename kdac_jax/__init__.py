"""kdac-jax: KDAC (KL-divergence regularised Distributional Actor-Critic) in JAX on MJX physics.

Start with `losses` (the paper's equations), `learner` (one gradient step) and `trainer`
(`make_train`, the fused loop); `checkpoint.load_policy` exports a trained policy.
"""
