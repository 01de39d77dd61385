"""The paper's math as small pure functions (Gong et al., KDAC; equation numbers are the paper's).

Shapes: B = batch, n = Monte-Carlo action samples, N = quantiles. Every function works under `jit`
with the number of clipped quantiles K traced: clipping is a sort plus a mask over the static N, so
one compiled program serves the whole K schedule (eq. 23).
"""

import chex
import jax
import jax.numpy as jnp


def num_clipped_quantiles(step, total_steps, num_quantiles, k_start, k_end, decay):
    """Number of clipped (dropped) top quantiles K, eq. 23.

    K = floor(max(k_start - (k_start - k_end) / (T * decay) * t, k_end) * N).

    Args:
      step: environment steps taken so far, t (may be traced).
      total_steps: total environment steps of the run, T.
      num_quantiles: N.
      k_start, k_end: fractions of N clipped at the start and at the end of the decay.
      decay: fraction of the run, d_decay, over which K decays from k_start to k_end.
    Returns:
      int32 scalar K.
    """
    t = jnp.asarray(step, jnp.float32)
    slope = (k_start - k_end) / (total_steps * decay)
    fraction = jnp.maximum(k_start - slope * t, k_end)
    return jnp.floor(fraction * num_quantiles).astype(jnp.int32)


def sort_quantiles(values):
    """Ascending along the last axis, the order the sorted quantile index of eqs. 21 and 25 refers to.

    Unstable: tied quantiles hold equal values, so their order cannot change the result, and a stable
    sort would carry an extra index operand through every compare. Each function below takes the sort
    it uses as `sort`: this one by default, `presorted` for the monotone quantile head, or
    `kdac_jax.kernels.cuda_sort.cuda_sort` (`sort_kernel: cuda`).
    """
    return jnp.sort(values, axis=-1, stable=False)


def presorted(values):
    """The sort of quantiles that come ascending already (the monotone quantile head): none at all."""
    return values


def boltzmann_softmax(values, eta, axis):
    """Boltzmann softmax operator of eq. 27: sum over `axis` of softmax(eta * values) * values.

    `jax.nn.softmax` subtracts the max, so large eta * values neither overflow nor underflow.
    """
    weights = jax.nn.softmax(eta * values, axis=axis)
    return jnp.sum(weights * values, axis=axis)


def sorted_anchor_and_boltzmann(q, eta, sort=sort_quantiles):
    """The per-state terms of eq. 25: each state's rows sorted, then its anchor row and the Boltzmann
    softmax (eq. 27) over its n sampled rows per sorted quantile index.

    Args:
      q: [R, 1 + n, N] target-critic quantiles of R states, unsorted: column 0 at the state's anchor
        action (a at s, a' at s'), columns 1..n at the n actions sampled around it (eq. 26).
      eta: Boltzmann temperature (KL regularisation strength).
      sort: the ascending sort along the last axis (`sort_quantiles`, `presorted`).
    Returns:
      ([R, N] sorted quantiles at the anchor, [R, N] B_eta theta_i(state)), indexed by sorted index.
      `kdac_jax.kernels.fused_target.sorted_anchor_and_boltzmann` is this in one CUDA kernel.
    """
    chex.assert_rank(q, 3)
    ranked = sort(q)
    return ranked[:, 0], boltzmann_softmax(ranked[:, 1:], eta, axis=1)


def kl_target_from_terms(anchor_s, b_s, b_next, reward, discount):
    """Eq. 25 from its per-state terms: T_i = theta_i(s, a) - B_eta theta_i(s) + r + discount *
    B_eta theta_i(s'), all indexed by sorted quantile index ([B, N], [B, N], [B, N], [B], [B])."""
    chex.assert_equal_shape([anchor_s, b_s, b_next])
    chex.assert_equal_shape_prefix([anchor_s, reward, discount], 1)
    return anchor_s - b_s + reward[:, None] + discount[:, None] * b_next


def kl_regularized_target(q_s, q_next, reward, discount, eta, sort=sort_quantiles):
    """KL-regularised distributional Bellman target, eq. 25 with eq. 27, per sorted quantile index.

    T_i = theta_i(s, a) - B_eta theta_i(s) + r + discount * B_eta theta_i(s').

    Both states come in one layout, so that the learner computes them in one target-critic pass,
    and each state's 1 + n rows are sorted in one call (the sorts are the largest kernels of an
    update on the GPU). One sort over both states measured no faster on the GPU and 42 % slower on
    a 2-core CPU (docs/BENCHMARKS.md).

    Args:
      q_s: [B, 1 + n, N] target-critic quantiles, unsorted: column 0 at (s, a), columns 1..n at the
        n actions sampled around a (eq. 26).
      q_next: [B, 1 + n, N] the same at s': columns 1..n at the n actions sampled around
        a' = pi(s'; phi-); column 0 (at a' itself) is not part of eq. 25 and is ignored.
      reward: [B].
      discount: [B], gamma, or 0 where s' is terminal.
      eta: Boltzmann temperature (KL regularisation strength).
      sort: the ascending sort along the last axis (`sort_quantiles`, `presorted`).
    Returns:
      [B, N] target indexed by sorted quantile index.
    """
    chex.assert_rank([q_s, q_next, reward, discount], [3, 3, 1, 1])
    chex.assert_equal_shape([q_s, q_next])
    anchor_s, b_s = sorted_anchor_and_boltzmann(q_s, eta, sort)
    _, b_next = sorted_anchor_and_boltzmann(q_next, eta, sort)
    return kl_target_from_terms(anchor_s, b_s, b_next, reward, discount)


def distributional_td_target(q_next, reward, discount, sort=sort_quantiles):
    """Target without KL regularisation (the paper's "no KL" ablation, eq. 19 on sorted quantiles).

    T_i = r + discount * sorted(theta(s', a'))_i.

    Args:
      q_next: [B, N] target-critic quantiles at (s', a' = pi(s'; phi-)), unsorted.
      reward: [B].
      discount: [B], gamma, or 0 where s' is terminal.
      sort: the ascending sort along the last axis (`sort_quantiles`, `presorted`).
    Returns:
      [B, N] target indexed by sorted quantile index.
    """
    chex.assert_rank([q_next, reward, discount], [2, 1, 1])
    chex.assert_equal_shape_prefix([q_next, reward, discount], 1)
    return reward[:, None] + discount[:, None] * sort(q_next)


def _kept_mask(num_quantiles, num_clipped):
    """[N] float mask, 1 for the lowest N - K sorted indices (eq. 21)."""
    return (jnp.arange(num_quantiles) < num_quantiles - num_clipped).astype(jnp.float32)


def huber(u, kappa):
    """Huber loss L_kappa(u), eq. 17."""
    abs_u = jnp.abs(u)
    return jnp.where(abs_u <= kappa, 0.5 * u**2, kappa * (abs_u - 0.5 * kappa))


def clipped_quantile_huber_loss(quantiles, target, num_clipped, kappa=1.0, sort=sort_quantiles):
    """Clipped quantile-regression Huber loss, eq. 28 (with eqs. 16-17), averaged over the batch.

    J = 1/(N-K)^2 sum_{i<N-K} sum_{j<N-K} rho_{tau_i}(T_j - theta_i(s, a)), tau_i = (2i + 1) / (2N),
    rho_tau(u) = |tau - 1{u < 0}| L_kappa(u).

    Args:
      quantiles: [B, N] current-critic outputs at (s, a), unsorted (sorted here; gradients flow
        through the sort to the selected outputs).
      target: [B, N] Bellman target indexed by sorted quantile index (no gradient is taken).
      num_clipped: K, int scalar (may be traced).
      kappa: Huber threshold.
      sort: the ascending sort along the last axis (`sort_quantiles`, `presorted`).
    Returns:
      scalar loss.
    """
    chex.assert_rank([quantiles, target], 2)
    chex.assert_equal_shape([quantiles, target])
    num_quantiles = quantiles.shape[-1]
    theta = sort(quantiles)
    tau = (2.0 * jnp.arange(num_quantiles) + 1.0) / (2.0 * num_quantiles)
    u = jax.lax.stop_gradient(target)[:, None, :] - theta[:, :, None]  # [B, i, j]
    rho = jnp.abs(tau[None, :, None] - (u < 0.0)) * huber(u, kappa)
    kept = _kept_mask(num_quantiles, num_clipped)
    pair_mask = kept[:, None] * kept[None, :]
    num_kept = jnp.asarray(num_quantiles - num_clipped, jnp.float32)
    per_sample = jnp.sum(rho * pair_mask, axis=(1, 2)) / num_kept**2
    return jnp.mean(per_sample)


def clipped_mean(quantiles, num_clipped, sort=sort_quantiles):
    """Mean of the lowest N - K sorted quantiles: Q_clip of eqs. 22 and 24, used by eq. 29.

    Args:
      quantiles: [B, N] critic outputs, unsorted.
      num_clipped: K, int scalar (may be traced).
      sort: the ascending sort along the last axis (`sort_quantiles`, `presorted`).
    Returns:
      [B] clipped means.
    """
    chex.assert_rank(quantiles, 2)
    num_quantiles = quantiles.shape[-1]
    kept = _kept_mask(num_quantiles, num_clipped)
    num_kept = jnp.asarray(num_quantiles - num_clipped, jnp.float32)
    return jnp.sum(sort(quantiles) * kept, axis=-1) / num_kept
