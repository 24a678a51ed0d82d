"""Mixture-of-Gaussians math: closed forms against brute force."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from preco_jax.model import mdn


def _random_mixture(seed, shape, k, dtype=np.float64):
    rng = np.random.default_rng(seed)
    logits = rng.normal(0, 1.5, shape + (k,))
    means = rng.normal(0, 2.0, shape + (k,))
    stddevs = np.exp(rng.uniform(np.log(0.2), np.log(2.0), shape + (k,)))  # unequal variances
    return logits.astype(dtype), means.astype(dtype), stddevs.astype(dtype)


def _grid_density(logits, means, stddevs, grid):
    """Naive density f(x) = sum_i w_i N(x; mu_i, s_i^2) on a grid, numpy float64, shape [G]."""
    w = np.exp(logits - logits.max())
    w = w / w.sum()
    z = (grid[:, None] - means) / stddevs
    return (w * np.exp(-0.5 * z**2) / (np.sqrt(2 * np.pi) * stddevs)).sum(-1)


GRID = np.linspace(-25, 25, 200_001)


@pytest.mark.parametrize("k", [1, 2, 3, 5])
def test_renyi2_matches_numerical_integral(k):
    logits, means, stddevs = _random_mixture(k, (3,), k)
    with jax.enable_x64(True):
        got = np.asarray(
            mdn.renyi2_entropy(jnp.asarray(logits), jnp.asarray(means), jnp.asarray(stddevs))
        )
    assert got.shape == (3,)
    for i in range(3):
        f = _grid_density(logits[i], means[i], stddevs[i], GRID)
        want = -np.log(np.trapezoid(f**2, GRID))
        np.testing.assert_allclose(got[i], want, rtol=0, atol=1e-7)


def test_renyi2_single_gaussian_and_float32_extremes():
    # One component: H2 = log(2 sqrt(pi) sigma).
    s = jnp.array([[0.1], [1.0], [7.0]], jnp.float32)
    h = mdn.renyi2_entropy(jnp.zeros_like(s), jnp.zeros_like(s), s)
    np.testing.assert_allclose(h, np.log(2 * np.sqrt(np.pi) * s[:, 0]), rtol=1e-6)
    # Far-apart narrow components and saturated logits stay finite (log-sum-exp).
    logits = jnp.array([[300.0, -300.0], [0.0, 0.0]])
    means = jnp.array([[0.0, 1e4], [-1e3, 1e3]])
    sd = jnp.array([[1e-3, 1e-3], [1e-3, 1e-3]])
    h = mdn.renyi2_entropy(logits, means, sd)
    assert np.all(np.isfinite(h))
    # Two equal-weight, non-overlapping copies add log 2 to the single-component value.
    np.testing.assert_allclose(h[1] - h[0], np.log(2.0), rtol=1e-5)


def test_log_prob_matches_naive_formula():
    logits, means, stddevs = _random_mixture(0, (4, 6), 3, np.float32)
    x = np.random.default_rng(1).normal(0, 3, (4, 6)).astype(np.float32)
    got = np.asarray(mdn.log_prob(logits, means, stddevs, x))
    assert got.shape == (4, 6)
    want = np.zeros((4, 6))
    for i in range(4):
        for j in range(6):
            want[i, j] = np.log(
                _grid_density(
                    logits[i, j], means[i, j], stddevs[i, j], x[i, j : j + 1].astype(np.float64)
                )[0]
            )
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("k", [1, 3])
def test_log_prob_integrates_to_one(k):
    logits, means, stddevs = _random_mixture(10 + k, (), k)
    with jax.enable_x64(True):
        comps = [jnp.asarray(a)[None, :] for a in (logits, means, stddevs)]  # broadcast to [G, K]
        lp = mdn.log_prob(*comps, jnp.asarray(GRID))
    np.testing.assert_allclose(np.trapezoid(np.exp(np.asarray(lp)), GRID), 1.0, atol=1e-8)


def test_renyi2_gradient_matches_finite_differences():
    logits, means, stddevs = _random_mixture(3, (2,), 3)
    with jax.enable_x64(True):
        args = tuple(jnp.asarray(a) for a in (logits, means, stddevs))

        def f(lg, mu, sd):
            return jnp.sum(mdn.renyi2_entropy(lg, mu, sd))

        check_grads(f, args, order=1, modes=["rev"], atol=1e-6, rtol=1e-6, eps=1e-6)
        # And log_prob's gradient in all inputs, including x.
        x = jnp.asarray([0.3, -1.2])
        check_grads(
            lambda *a: jnp.sum(mdn.log_prob(*a)), args + (x,), order=1, modes=["rev"], eps=1e-6
        )


def test_moments_cdf_and_quantiles():
    logits, means, stddevs = _random_mixture(5, (3,), 3)
    with jax.enable_x64(True):
        a = tuple(jnp.asarray(v) for v in (logits, means, stddevs))
        m, v = np.asarray(mdn.mean(*a)), np.asarray(mdn.variance(*a))
        qs = jnp.asarray([0.05, 0.5, 0.95])
        quant = np.asarray(jax.vmap(lambda q: mdn.quantile(*a, q))(qs))  # [3 q, 3 mixtures]
        back = np.asarray(jax.vmap(lambda x: mdn.cdf(*a, x))(jnp.asarray(quant)))
    np.testing.assert_allclose(back, np.broadcast_to(np.asarray(qs)[:, None], (3, 3)), atol=1e-9)
    for i in range(3):
        f = _grid_density(logits[i], means[i], stddevs[i], GRID)
        em = np.trapezoid(GRID * f, GRID)
        np.testing.assert_allclose(m[i], em, atol=1e-7)
        np.testing.assert_allclose(v[i], np.trapezoid((GRID - em) ** 2 * f, GRID), atol=1e-6)
        cdf = np.cumsum(f) * (GRID[1] - GRID[0])
        np.testing.assert_allclose(quant[1, i], GRID[np.searchsorted(cdf, 0.5)], atol=1e-3)


def test_sample_moments():
    logits, means, stddevs = _random_mixture(7, (2,), 2, np.float32)
    keys = jax.random.split(jax.random.PRNGKey(0), 40_000)
    xs = np.asarray(jax.vmap(lambda k: mdn.sample(k, logits, means, stddevs))(keys))  # [S, 2]
    m, v = (
        np.asarray(mdn.mean(logits, means, stddevs)),
        np.asarray(mdn.variance(logits, means, stddevs)),
    )
    se = np.sqrt(v / xs.shape[0])
    assert np.all(np.abs(xs.mean(0) - m) < 5 * se)
    np.testing.assert_allclose(xs.var(0), v, rtol=0.05)
