"""Per-step MPC costs ``C(h_t, u_t)`` built from the decoder (paper Sections 5, 6, 7).

Notation: ``h`` hidden state, ``u`` [A] action, ``D`` sensor dimensions, ``K`` mixture
components. ``decode(params, h) -> (logits, means, stddevs)``, each [D, K] in raw sensor
units (the PreCo model's ``model.decode`` returns such a ``Mixture`` NamedTuple), gives
``f_i``, the predicted distribution of sensor ``i``.

Every factory returns ``cost(params, h, u) -> scalar`` for ``planner.make_planner``, which sums
it over the horizon, so each objective is a sum over time and over the chosen dimensions as
in the paper:

  max entropy (exploration, Section 6):  C = -sum_i w_i H_2(f_i)
  min entropy (Appendix, Fig. min-entropy): C = +sum_i w_i H_2(f_i)
  max fingertip pressure (Section 7):    C = -sum_{i in idx} E[f_i]
  min class entropy (Section 5, planning through a diagnostic model):
                                         C = -sum_c p_c(h) log p_c(h),  p = softmax(g(h))
  any function of the state (e.g. a diagnostic's output), ``from_function``.

``H_2(f) = -log int f(x)^2 dx`` is the closed-form Renyi-2 entropy of a Gaussian mixture,
``preco_jax.model.mdn.renyi2_entropy``; it is imported when an entropy objective is built, so this
module imports without the model code.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import chex
import jax
import jax.numpy as jnp

Array = jax.Array
Params = Any
Decode = Callable[[Params, Any], tuple[Array, Array, Array]]
Cost = Callable[[Params, Any, Array], Array]


def _mixture_mean(logits: Array, means: Array) -> Array:
    """Mean of each mixture: ``sum_k softmax(logits)_k means_k``.

    Args:
      logits: [..., K] unnormalised component log-weights.
      means: [..., K] component means.

    Returns:
      [...] mixture means.
    """
    chex.assert_equal_shape([logits, means])
    return jnp.sum(jax.nn.softmax(logits, axis=-1) * means, axis=-1)


def _entropy_cost(decode: Decode, weights: Array | None, sign: float) -> Cost:
    from preco_jax.model.mdn import renyi2_entropy  # lazy: see module docstring

    w = None if weights is None else jnp.asarray(weights)

    def cost(params, h, u):
        del u
        logits, means, stddevs = decode(params, h)
        chex.assert_rank([logits, means, stddevs], 2)
        chex.assert_equal_shape([logits, means, stddevs])
        entropy = renyi2_entropy(logits, means, stddevs)  # [D]
        chex.assert_shape(entropy, logits.shape[:1])
        if w is not None:
            chex.assert_shape(w, entropy.shape)
            entropy = w.astype(entropy.dtype) * entropy
        return sign * jnp.sum(entropy)

    return cost


def make_max_entropy(decode: Decode, weights: Array | Sequence[float] | None = None) -> Cost:
    """Information-seeking cost ``C(h, u) = -sum_i w_i H_2(f_i)`` (paper Section 6).

    Args:
      decode: ``(params, h) -> (logits, means, stddevs)``, each [D, K].
      weights: optional [D] per-dimension weights (default all ones); a zero drops a sensor.

    Returns:
      ``cost(params, h, u) -> scalar``.
    """
    return _entropy_cost(decode, weights, -1.0)


def make_min_entropy(decode: Decode, weights: Array | Sequence[float] | None = None) -> Cost:
    """Certainty-seeking cost ``C(h, u) = +sum_i w_i H_2(f_i)``; arguments as ``make_max_entropy``."""
    return _entropy_cost(decode, weights, 1.0)


def make_max_sensor_sum(decode: Decode, indices: Array | Sequence[int]) -> Cost:
    """Cost ``C(h, u) = -sum_{i in indices} E[f_i]``, e.g. total fingertip pressure (Section 7).

    The indices are not fixed here: the caller passes the environment's sensor group (e.g.
    the fingertip touch sensors) as an index array into the decoder's D dimensions.

    Args:
      decode: ``(params, h) -> (logits, means, stddevs)``, each [D, K].
      indices: [N] int indices of the sensors whose predicted mean is maximised.

    Returns:
      ``cost(params, h, u) -> scalar``.
    """
    idx = jnp.asarray(indices, jnp.int32)
    chex.assert_rank(idx, 1)

    def cost(params, h, u):
        del u
        logits, means, _ = decode(params, h)
        chex.assert_rank(means, 2)
        return -jnp.sum(_mixture_mean(logits, means)[idx])

    return cost


make_max_fingertip_pressure = make_max_sensor_sum


def make_min_class_entropy(logits_fn: Callable[[Params, Any], Array]) -> Cost:
    """Identification cost ``C(h, u) = H(softmax(g(h)))``, the Shannon entropy (nats) of a
    classifier's belief about a hidden property read off the state, e.g. a diagnostic's
    shape logits (``control/identify.py``): planning makes the reader sure.

    Args:
      logits_fn: ``(params, h) -> [C]`` unnormalised class log-probabilities.

    Returns:
      ``cost(params, h, u) -> scalar`` in ``[0, log C]``.
    """

    def cost(params, h, u):
        del u
        logits = logits_fn(params, h)
        chex.assert_rank(logits, 1)
        logp = jax.nn.log_softmax(logits)
        return -jnp.sum(jnp.exp(logp) * logp)

    return cost


def from_function(fn: Callable[[Params, Any, Array], Array], maximize: bool = False) -> Cost:
    """Wraps any differentiable ``fn(params, h, u) -> array`` as a cost (summed over its output).

    E.g. a diagnostic model's predicted probability of a hidden property: ``params`` may then
    be a pytree holding both the dynamics model's and the diagnostic's weights.

    Args:
      fn: ``(params, h, u [A]) -> [...]``.
      maximize: if True the cost is ``-sum fn``, else ``+sum fn``.

    Returns:
      ``cost(params, h, u) -> scalar``.
    """
    sign = -1.0 if maximize else 1.0

    def cost(params, h, u):
        return sign * jnp.sum(fn(params, h, u))

    return cost


def add(costs: Sequence[Cost], weights: Sequence[float] | None = None) -> Cost:
    """Weighted sum of costs, e.g. an objective plus a small action penalty."""
    costs = tuple(costs)
    weights = (1.0,) * len(costs) if weights is None else tuple(weights)
    if len(weights) != len(costs):
        raise ValueError(f"{len(costs)} costs but {len(weights)} weights")

    def cost(params, h, u):
        return sum(w * c(params, h, u) for w, c in zip(weights, costs, strict=True))

    return cost
