"""Each equation of kdac_jax.losses against a plain NumPy computation on random inputs."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kdac_jax import losses

from conftest import np_boltzmann, np_target

RNG = np.random.default_rng(0)


def np_num_clipped(t, T, N, k_start, k_end, decay):
    frac = max(np.float32(k_start) - np.float32((k_start - k_end) / (T * decay)) * np.float32(t),
               np.float32(k_end))
    return int(np.floor(np.float32(frac) * np.float32(N)))


def np_huber(u, kappa):
    return np.where(np.abs(u) <= kappa, 0.5 * u**2, kappa * (np.abs(u) - 0.5 * kappa))


def np_loss(quantiles, target, K, kappa):
    """Eq. 28 written as the paper's double sum, loop by loop."""
    B, N = quantiles.shape
    theta = np.sort(quantiles, axis=-1)
    total = 0.0
    for b in range(B):
        acc = 0.0
        for i in range(N - K):
            tau = (2 * i + 1) / (2 * N)
            for j in range(N - K):
                u = target[b, j] - theta[b, i]
                acc += abs(tau - float(u < 0)) * np_huber(u, kappa)
        total += acc / (N - K) ** 2
    return total / B


@pytest.mark.parametrize("t", [0, 1, 1234, 40_000, 399_999, 400_000, 999_999])
def test_num_clipped_quantiles_matches_eq23(t):
    args = (1_000_000, 200, 0.1, 0.01, 0.4)
    assert int(losses.num_clipped_quantiles(t, *args)) == np_num_clipped(t, *args)


def test_num_clipped_quantiles_schedule_endpoints_and_traced_step():
    k = jax.jit(lambda t: losses.num_clipped_quantiles(t, 1000, 200, 0.1, 0.01, 0.4))
    assert int(k(0)) == 20 and int(k(1000)) == 2
    ks = np.array([int(k(t)) for t in range(0, 1001, 50)])
    assert np.all(np.diff(ks) <= 0), ks
    assert k(jnp.int32(5)).dtype == jnp.int32


def test_boltzmann_softmax_matches_numpy_and_limits():
    values = RNG.normal(size=(4, 7, 5)).astype(np.float32)
    for eta in (0.01, 1.0, 7.0):
        np.testing.assert_allclose(losses.boltzmann_softmax(values, eta, 1),
                                   np_boltzmann(values, eta, 1), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(losses.boltzmann_softmax(values, 1e-6, 1), values.mean(1), atol=1e-5)


def test_boltzmann_softmax_large_eta_is_finite_and_tends_to_max():
    values = (1000.0 * RNG.normal(size=(3, 6))).astype(np.float32)
    out = losses.boltzmann_softmax(values, 1e4, axis=1)
    assert np.all(np.isfinite(out))
    np.testing.assert_allclose(out, values.max(1), rtol=1e-6)


def target_inputs(B, n, N):
    """(q_sa, q_s_mc, q_next_mc) and the [B, 1 + n, N] layout kl_regularized_target takes, with a
    column 0 at s' that eq. 25 does not use."""
    q_sa, q_s_mc, q_next_mc, q_next_anchor = (RNG.normal(size=shape).astype(np.float32) for shape in
                                              [(B, N), (B, n, N), (B, n, N), (B, N)])
    q_s = np.concatenate([q_sa[:, None], q_s_mc], 1)
    q_next = np.concatenate([q_next_anchor[:, None], q_next_mc], 1)
    return (q_sa, q_s_mc, q_next_mc), (q_s, q_next)


@pytest.mark.parametrize("eta", [0.5, 1.0, 50.0])
def test_kl_regularized_target_matches_eq25_with_terminals(eta):
    B, n, N = 6, 5, 9
    parts, (q_s, q_next) = target_inputs(B, n, N)
    reward = RNG.normal(size=B).astype(np.float32)
    discount = np.where(np.arange(B) % 2 == 0, 0.99, 0.0).astype(np.float32)  # odd rows terminal
    got = losses.kl_regularized_target(q_s, q_next, reward, discount, eta)
    want = np_target(*parts, reward, discount, eta)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    # terminal rows ignore s' entirely
    other_next = losses.kl_regularized_target(q_s, q_next + 100.0, reward, discount, eta)
    np.testing.assert_allclose(got[1::2], other_next[1::2], rtol=1e-6)
    assert not np.allclose(got[0::2], other_next[0::2])


def test_kl_regularized_target_ignores_column_0_at_next_state():
    _, (q_s, q_next) = target_inputs(3, 4, 5)
    r, d = np.ones(3, np.float32), np.full(3, 0.9, np.float32)
    moved = q_next.copy()
    moved[:, 0] += 1e3
    np.testing.assert_array_equal(losses.kl_regularized_target(q_s, q_next, r, d, 1.0),
                                  losses.kl_regularized_target(q_s, moved, r, d, 1.0))


def test_kl_regularized_target_sorts_inputs_itself():
    _, (q_s, q_next) = target_inputs(2, 3, 4)
    r, d = np.ones(2, np.float32), np.full(2, 0.9, np.float32)
    perm = RNG.permutation(4)
    a = losses.kl_regularized_target(q_s, q_next, r, d, 1.0)
    b = losses.kl_regularized_target(q_s[..., perm], q_next[..., perm], r, d, 1.0)
    np.testing.assert_allclose(a, b, rtol=1e-6)


def test_distributional_td_target():
    q_next = RNG.normal(size=(3, 5)).astype(np.float32)
    r, d = np.array([1.0, 2.0, 3.0], np.float32), np.array([0.99, 0.0, 0.5], np.float32)
    np.testing.assert_allclose(losses.distributional_td_target(q_next, r, d),
                               r[:, None] + d[:, None] * np.sort(q_next, -1), rtol=1e-6)


@pytest.mark.parametrize("K", [0, 1, 5, 9])  # N = 10: K = 9 keeps a single quantile
def test_clipped_quantile_huber_loss_matches_eq28(K):
    B, N = 4, 10
    quantiles = (2.0 * RNG.normal(size=(B, N))).astype(np.float32)
    target = (2.0 * RNG.normal(size=(B, N))).astype(np.float32)
    got = losses.clipped_quantile_huber_loss(quantiles, target, K, kappa=1.0)
    np.testing.assert_allclose(got, np_loss(quantiles, target, K, 1.0), rtol=1e-5)
    got_k2 = losses.clipped_quantile_huber_loss(quantiles, target, K, kappa=2.0)
    np.testing.assert_allclose(got_k2, np_loss(quantiles, target, K, 2.0), rtol=1e-5)


def test_clipped_quantile_huber_loss_ignores_clipped_entries():
    B, N, K = 3, 8, 3
    quantiles = RNG.normal(size=(B, N)).astype(np.float32)
    target = RNG.normal(size=(B, N)).astype(np.float32)
    base = losses.clipped_quantile_huber_loss(quantiles, target, K)
    changed_target = target.copy()
    changed_target[:, N - K:] += 50.0
    np.testing.assert_allclose(losses.clipped_quantile_huber_loss(quantiles, changed_target, K), base)
    # raising the largest current quantiles keeps them clipped: no change either
    top = np.argsort(quantiles, -1)[:, -1]
    raised = quantiles.copy()
    raised[np.arange(B), top] += 50.0
    np.testing.assert_allclose(losses.clipped_quantile_huber_loss(raised, target, K), base, rtol=1e-6)


def test_clipped_quantile_huber_loss_gradient_only_to_kept_quantiles():
    """Draws of its own (not the module's RNG, whose state depends on which tests ran before in
    the worker): a kept quantile's gradient can cancel to exactly 0 for some draws."""
    B, N, K = 2, 6, 2
    rng = np.random.default_rng(17)
    quantiles = rng.normal(size=(B, N)).astype(np.float32)
    target = rng.normal(size=(B, N)).astype(np.float32)
    g_q, g_t = jax.grad(losses.clipped_quantile_huber_loss, argnums=(0, 1))(quantiles, target, K)
    ranks = np.argsort(np.argsort(quantiles, -1), -1)
    assert np.all(g_q[ranks >= N - K] == 0.0)
    assert np.all(g_q[ranks < N - K] != 0.0)
    assert np.all(g_t == 0.0)  # target is a stop-gradient constant


@pytest.mark.parametrize("K", [0, 3, 7])
def test_clipped_mean(K):
    q = RNG.normal(size=(5, 8)).astype(np.float32)
    want = np.sort(q, -1)[:, : 8 - K].mean(-1)
    np.testing.assert_allclose(losses.clipped_mean(q, K), want, rtol=1e-5, atol=1e-6)
    g = jax.grad(lambda x: losses.clipped_mean(x, K).sum())(q)
    ranks = np.argsort(np.argsort(q, -1), -1)
    np.testing.assert_allclose(g, np.where(ranks < 8 - K, 1.0 / (8 - K), 0.0), rtol=1e-6)


def test_one_jit_serves_changing_k():
    traces = []

    @jax.jit
    def f(quantiles, target, k):
        traces.append(1)
        return losses.clipped_quantile_huber_loss(quantiles, target, k), losses.clipped_mean(quantiles, k)

    q = RNG.normal(size=(3, 10)).astype(np.float32)
    t = RNG.normal(size=(3, 10)).astype(np.float32)
    for k in range(10):
        loss, mean = f(q, t, jnp.int32(k))
        np.testing.assert_allclose(loss, np_loss(q, t, k, 1.0), rtol=1e-5)
        np.testing.assert_allclose(mean, np.sort(q, -1)[:, : 10 - k].mean(-1), rtol=1e-5, atol=1e-6)
    assert len(traces) == 1


def test_shape_checks_reject_mismatched_inputs():
    with pytest.raises(AssertionError):
        losses.clipped_quantile_huber_loss(np.zeros((2, 4)), np.zeros((2, 5)), 0)
    with pytest.raises(AssertionError):
        losses.kl_regularized_target(np.zeros((2, 3, 4)), np.zeros((2, 3, 4)), np.zeros(3),
                                     np.zeros(2), 1.0)
    with pytest.raises(AssertionError):
        losses.kl_regularized_target(np.zeros((2, 3, 4)), np.zeros((2, 2, 4)), np.zeros(2),
                                     np.zeros(2), 1.0)
