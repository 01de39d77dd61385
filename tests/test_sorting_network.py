"""The sorting network (`sort_kernel: network`, auto's choice on a CPU): jnp.sort's values for rows
of every length, awkward values included, its gradient, the losses with it, and which sort a
config gets."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kdac_jax import losses
from kdac_jax.algorithms import kdac
from kdac_jax.config import ConfigError, make_config
from kdac_jax.kernels.sorting_network import network_sort

from test_cuda_sort import assert_losses_with, awkward_rows


def test_network_sorts_as_jnp_sort():
    """Rows of any length (padded to a power of two inside: one, a power of two, and the lengths
    just above one, up to 200), with ties, signed zeros, infinities and NaNs: jnp.sort's values
    (NaN last; -0.0 equals +0.0 here), under jit, leading axes kept."""
    rows = jnp.tile(awkward_rows(), (1, 6))
    for width in (1, 2, 3, 5, 16, 17, 25, 100, 129, 200):
        x = rows[:, :width].reshape(2, 3, width)
        ranked = jax.jit(network_sort)(x)
        assert ranked.shape == x.shape
        np.testing.assert_array_equal(ranked, jnp.sort(x, axis=-1))  # NaNs compare equal here
        assert int(jnp.isnan(ranked).sum()) == int(jnp.isnan(x).sum())  # the padding stays out


def test_network_gradient_is_jnp_sorts():
    """Each sorted slot's cotangent goes to the input it came from, as jnp.sort's, also vmapped."""
    x = jax.random.normal(jax.random.PRNGKey(3), (3, 8, 50))
    cotangent = jax.random.normal(jax.random.PRNGKey(4), x.shape)
    grad = lambda sort: jax.jit(jax.grad(lambda v: jnp.sum(sort(v) ** 2 * cotangent)))(x)
    np.testing.assert_array_equal(grad(network_sort), grad(lambda v: jnp.sort(v, axis=-1)))
    np.testing.assert_array_equal(jax.vmap(network_sort)(x), jnp.sort(x, axis=-1))
    assert not np.allclose(grad(network_sort), 2 * x * cotangent)  # the sort moved the cotangents


def test_losses_with_the_network_equal_losses_with_jnp_sort():
    assert_losses_with(network_sort, 25)


def test_auto_is_the_network_on_a_cpu_and_each_choice_is_its_sort(monkeypatch):
    config = make_config({"env": "point_mass", "num_quantiles": 8, "mc_samples": 2})
    assert config.sort_kernel == "auto"
    pick = lambda **change: kdac.quantile_sort(dataclasses.replace(config, **change))
    assert pick() is network_sort and jax.default_backend() == "cpu"
    assert pick(sort_kernel="network") is network_sort
    assert pick(sort_kernel="xla") is losses.sort_quantiles
    assert "quantile sorts: the sorting network (sort_kernel=auto)" in kdac.start_notes(config)
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    assert pick() is losses.sort_quantiles  # XLA's GPU sort is itself a bitonic kernel
    assert "quantile sorts: XLA's sort (sort_kernel=auto)" in kdac.start_notes(config)


def test_the_monotone_head_takes_no_sort():
    with pytest.raises(ConfigError, match="sort_kernel='network' is invalid: must be auto or xla "
                                          "with quantile_head=monotone"):
        make_config({"env": "point_mass", "quantile_head": "monotone", "sort_kernel": "network"})
    config = make_config({"env": "point_mass", "quantile_head": "monotone"})
    assert kdac.quantile_sort(config) is losses.presorted
    assert not any(note.startswith("quantile sorts") for note in kdac.start_notes(config))
