"""TQC, the paper's multi-critic distributional baseline (Kuznetsov et al. 2020, "Controlling
Overestimation Bias with Truncated Mixture of Continuous Distributional Quantile Critics"): SAC's
actor and temperature (`kdac_jax.algorithms.sac`) with `num_critics` quantile critics of N = num_quantiles
atoms each.

- target: the C x N atoms of Z'_i(s', a'), a' ~ pi(.|s'), pooled and sorted; the top d x C dropped
  (d = round(drop_share x N) per critic); y_j = r + gamma (1 - d) (z_(j) - alpha log pi(a'|s')),
  j < (N - d) C;
- loss: each critic's quantile Huber loss (kappa 1) against every kept target atom, at the
  midpoints tau_i = (2i + 1) / 2N, averaged over the batch, critics, atoms and targets;
- the actor ascends the mean of all C x N atoms (minus alpha log pi), as TQC's reference code.
The paper's 200 atoms per critic with d = 16 (TQC's share of 2 in 25) are the default; TQC's own
setting is `--num_quantiles 25` (d = 2). Fields read: SAC's, plus its own (`tqc_settings`).
"""

import jax.numpy as jnp

from kdac_jax.algorithms.sac import SoftCritic, make_policy, make_soft_actor_critic
from kdac_jax.algorithms.tqc_settings import dropped_per_critic
from kdac_jax.learner import Learner
from kdac_jax.networks import CriticEnsemble

__all__ = ["make_learner", "make_policy"]


def truncated_mixture_target(q_next, log_prob_next, alpha, reward, discount, kept: int):
    """q_next [C, B, N] -> [B, kept]: the smallest `kept` of the pooled C x N atoms, as targets."""
    pooled = jnp.sort(jnp.moveaxis(q_next, 0, 1).reshape(q_next.shape[1], -1), axis=-1)[:, :kept]
    return reward[:, None] + discount[:, None] * (pooled - alpha * log_prob_next[:, None])


def quantile_huber_loss(q, target):
    """TQC's loss: q [C, B, N] atoms at tau_i = (2i + 1) / 2N, target [B, M] ->
    mean over b, c, i, j of |tau_i - 1{u < 0}| huber(u), u = y_j - q_i (kappa 1)."""
    num_quantiles = q.shape[-1]
    tau = (jnp.arange(num_quantiles) + 0.5) / num_quantiles
    u = target[None, :, None, :] - q[..., None]  # [C, B, N, M]
    huber = jnp.where(jnp.abs(u) > 1.0, jnp.abs(u) - 0.5, 0.5 * u ** 2)
    return jnp.mean(jnp.abs(tau[:, None] - (u < 0).astype(jnp.float32)) * huber)


def make_learner(config, obs_size: int, action_size: int) -> Learner:
    kept = (config.num_quantiles - dropped_per_critic(config)) * config.num_critics
    soft = SoftCritic(
        module=CriticEnsemble(config.num_critics, config.num_quantiles,
                              tuple(config.critic_hidden), config.critic_layer_norm,
                              config.matmul_dtype),
        target=lambda q, log_prob, alpha, reward, discount, key: truncated_mixture_target(
            q, log_prob, alpha, reward, discount, kept),
        loss=quantile_huber_loss, estimate=lambda q: jnp.mean(q, axis=(0, 2)))
    return make_soft_actor_critic(config, obs_size, action_size, soft)
