"""Independent one-dimensional mixtures of Gaussians, as the PreCo decoder predicts them.

Notation: a mixture over one scalar x has ``K`` components with weights
``alpha = softmax(logits)``, means ``mu`` and standard deviations ``sigma``:

    f(x) = sum_i alpha_i N(x | mu_i, sigma_i^2).

All functions take the component arrays with the components on the LAST axis,
``logits, means, stddevs: [..., K]`` (any leading batch shape, e.g. ``[D, K]`` for one
prediction of ``D`` sensors), and return arrays of the leading shape ``[...]``.

Rényi entropy of order 2 (paper Section 5.2 and Appendix A), closed form for components
with different variances, computed with a log-sum-exp over the K*K pairs:

    H_2(f) = -log int f(x)^2 dx
           = -log sum_ij alpha_i alpha_j N(mu_i | mu_j, sigma_i^2 + sigma_j^2).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

# float32-rounded like jnp.log would give, without touching a JAX backend at import time
# (jax.distributed.initialize must run before any JAX computation).
_LOG_2PI = float(np.float32(math.log(2 * math.pi)))


class Mixture(NamedTuple):
    """Per-dimension mixture parameters, each ``[..., K]`` (``[D, K]`` from the decoder)."""

    logits: jax.Array
    means: jax.Array
    stddevs: jax.Array


def _log_weights(logits: jax.Array) -> jax.Array:
    return jax.nn.log_softmax(logits, axis=-1)


def log_prob(logits: jax.Array, means: jax.Array, stddevs: jax.Array, x: jax.Array) -> jax.Array:
    """log f(x) per mixture.

    Args:
      logits, means, stddevs: ``[..., K]``.
      x: ``[...]``.
    Returns:
      ``[...]`` log densities.
    """
    x = x[..., None]
    z = (x - means) / stddevs
    comp = -0.5 * z**2 - jnp.log(stddevs) - 0.5 * _LOG_2PI
    return jax.nn.logsumexp(_log_weights(logits) + comp, axis=-1)


def renyi2_entropy(logits: jax.Array, means: jax.Array, stddevs: jax.Array) -> jax.Array:
    """Closed-form Rényi-2 entropy ``-log int f^2`` per mixture (Appendix A).

    Args:
      logits, means, stddevs: ``[..., K]``.
    Returns:
      ``[...]`` entropies in nats; differentiable in all three inputs.
    """
    log_w = _log_weights(logits)
    var = stddevs**2
    pair_var = var[..., :, None] + var[..., None, :]  # [..., K, K]
    diff = means[..., :, None] - means[..., None, :]
    log_overlap = -0.5 * diff**2 / pair_var - 0.5 * (_LOG_2PI + jnp.log(pair_var))
    terms = log_w[..., :, None] + log_w[..., None, :] + log_overlap
    return -jax.nn.logsumexp(terms, axis=(-2, -1))


def mean(logits: jax.Array, means: jax.Array, stddevs: jax.Array) -> jax.Array:
    """Mixture mean ``sum_i alpha_i mu_i``: ``[..., K] -> [...]``."""
    del stddevs
    return jnp.sum(jax.nn.softmax(logits, axis=-1) * means, axis=-1)


def variance(logits: jax.Array, means: jax.Array, stddevs: jax.Array) -> jax.Array:
    """Mixture variance ``sum_i alpha_i (sigma_i^2 + (mu_i - m)^2)``: ``[..., K] -> [...]``."""
    w = jax.nn.softmax(logits, axis=-1)
    m = jnp.sum(w * means, axis=-1, keepdims=True)
    return jnp.sum(w * (stddevs**2 + (means - m) ** 2), axis=-1)


def cdf(logits: jax.Array, means: jax.Array, stddevs: jax.Array, x: jax.Array) -> jax.Array:
    """P(X <= x) per mixture: component arrays ``[..., K]``, ``x: [...]`` -> ``[...]``."""
    w = jax.nn.softmax(logits, axis=-1)
    z = (x[..., None] - means) / stddevs
    return jnp.sum(w * jax.scipy.stats.norm.cdf(z), axis=-1)


def quantile(
    logits: jax.Array,
    means: jax.Array,
    stddevs: jax.Array,
    q: float | jax.Array,
    num_iters: int = 60,
) -> jax.Array:
    """The q-quantile per mixture, by bisection on the CDF (for plots; not differentiated).

    Args:
      logits, means, stddevs: ``[..., K]``.
      q: scalar or ``[...]`` probabilities in (0, 1).
      num_iters: bisection steps; 60 halvings resolve the bracket to float precision.
    Returns:
      ``[...]`` values x with cdf(x) = q.
    """
    lo = jnp.min(means - 12.0 * stddevs, axis=-1)
    hi = jnp.max(means + 12.0 * stddevs, axis=-1)
    q = jnp.broadcast_to(jnp.asarray(q, means.dtype), lo.shape)

    def body(_, bounds):
        lo, hi = bounds
        mid = 0.5 * (lo + hi)
        below = cdf(logits, means, stddevs, mid) < q
        return jnp.where(below, mid, lo), jnp.where(below, hi, mid)

    lo, hi = jax.lax.fori_loop(0, num_iters, body, (lo, hi))
    return 0.5 * (lo + hi)


def sample(rng: jax.Array, logits: jax.Array, means: jax.Array, stddevs: jax.Array) -> jax.Array:
    """One draw per mixture: component arrays ``[..., K]`` -> ``[...]``."""
    k_comp, k_noise = jax.random.split(rng)
    idx = jax.random.categorical(k_comp, logits, axis=-1)
    mu = jnp.take_along_axis(means, idx[..., None], axis=-1)[..., 0]
    sd = jnp.take_along_axis(stddevs, idx[..., None], axis=-1)[..., 0]
    return mu + sd * jax.random.normal(k_noise, mu.shape, means.dtype)
