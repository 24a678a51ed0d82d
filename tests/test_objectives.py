"""Tests for preco_jax.control.objectives: values against brute force, gradients, index selection."""

import jax
import jax.numpy as jnp
import numpy as np

from preco_jax.control import objectives
from preco_jax.control.planner import PlannerConfig, make_planner
from preco_jax.model.mdn import Mixture

D, K, S, A = 4, 2, 5, 3


def _decoder_params(seed=0, dtype=jnp.float32):
    ks = jax.random.split(jax.random.key(seed), 4)
    return {
        "logits": jax.random.normal(ks[0], (S, D * K), dtype),
        "means": jax.random.normal(ks[1], (S, D * K), dtype),
        "stddevs": 0.5 * jax.random.normal(ks[2], (S, D * K), dtype),
        "dyn": 0.5 * jax.random.normal(ks[3], (S + A, S), dtype),
    }


def _decode(p, h):
    """A tiny linear decoder: h [S] -> Mixture of [D, K] arrays."""
    logits = (h @ p["logits"]).reshape(D, K)
    means = (h @ p["means"]).reshape(D, K)
    stddevs = 0.2 + jax.nn.softplus((h @ p["stddevs"]).reshape(D, K))
    return Mixture(logits, means, stddevs)


def _dynamics(p, h, u):
    return jnp.tanh(jnp.concatenate([h, u]) @ p["dyn"])


def _brute_force_renyi2(logits, means, stddevs):
    """-log int f(x)^2 dx per dimension by trapezoidal quadrature on a fine grid (float64)."""
    logits, means, stddevs = (np.asarray(a, np.float64) for a in (logits, means, stddevs))
    x = np.linspace(-15.0, 15.0, 60001)
    w = np.exp(logits - logits.max(-1, keepdims=True))
    w /= w.sum(-1, keepdims=True)
    out = []
    for i in range(logits.shape[0]):
        z = (x[:, None] - means[i]) / stddevs[i]
        f = np.sum(w[i] * np.exp(-0.5 * z**2) / (np.sqrt(2 * np.pi) * stddevs[i]), axis=-1)
        out.append(-np.log(np.trapezoid(f**2, x)))
    return np.array(out)


def test_entropy_costs_match_brute_force_with_weights():
    p = _decoder_params()
    h = jax.random.normal(jax.random.key(5), (S,))
    u = jnp.zeros(A)
    h2 = _brute_force_renyi2(*_decode(p, h))  # [D]
    weights = np.array([1.0, 0.0, 2.0, 0.5])
    max_ent = objectives.make_max_entropy(_decode)
    max_ent_w = objectives.make_max_entropy(_decode, weights)
    min_ent_w = objectives.make_min_entropy(_decode, weights)
    np.testing.assert_allclose(max_ent(p, h, u), -h2.sum(), rtol=1e-5)
    np.testing.assert_allclose(max_ent_w(p, h, u), -(weights * h2).sum(), rtol=1e-5)
    np.testing.assert_allclose(min_ent_w(p, h, u), (weights * h2).sum(), rtol=1e-5)


def test_entropy_objective_gradient_matches_finite_differences_float64():
    """d/du of the planner's total max-entropy cost (rollout + decoder + H_2), float64."""
    with jax.enable_x64(True):
        p = _decoder_params(1, jnp.float64)
        config = PlannerConfig(horizon=4, action_size=A, iterations=1)
        planner = make_planner(config, _dynamics, objectives.make_max_entropy(_decode))
        h0 = jax.random.normal(jax.random.key(6), (S,), jnp.float64)
        u = 0.3 * jax.random.normal(jax.random.key(7), (4, A), jnp.float64)
        assert u.dtype == jnp.float64

        def total(u):
            return jnp.sum(planner.rollout(p, h0, u)[1])

        grad = np.asarray(jax.jit(jax.grad(total))(u))
        eps = 1e-6
        basis = eps * jnp.eye(u.size, dtype=u.dtype).reshape(-1, *u.shape)
        batched = jax.jit(jax.vmap(total))
        fd = np.asarray((batched(u + basis) - batched(u - basis)) / (2 * eps)).reshape(u.shape)
        assert np.abs(grad).max() > 1e-3  # the objective depends on the controls
        np.testing.assert_allclose(grad, fd, rtol=1e-6, atol=1e-8)


def test_max_sensor_sum_picks_named_indices():
    p = _decoder_params(2)
    h = jax.random.normal(jax.random.key(8), (S,))
    u = jnp.zeros(A)
    idx = np.array([3, 1])
    cost = objectives.make_max_fingertip_pressure(_decode, idx)
    logits, means, _ = _decode(p, h)
    w = np.asarray(jax.nn.softmax(logits, axis=-1))
    expected = -(w * np.asarray(means)).sum(-1)[idx].sum()
    np.testing.assert_allclose(cost(p, h, u), expected, rtol=1e-6)

    # Only the named dimensions' mixtures influence the cost.
    def cost_of_mixture(m):
        return objectives.make_max_sensor_sum(lambda _p, _h: m, idx)(None, None, u)

    g = jax.grad(cost_of_mixture)(Mixture(logits, means, jnp.ones((D, K))))
    touched = np.abs(np.asarray(g.means)).sum(-1) > 0
    np.testing.assert_array_equal(touched, np.isin(np.arange(D), idx))
    np.testing.assert_array_equal(np.asarray(g.stddevs), 0.0)


def test_from_function_and_add():
    def diag(p, h, u):
        return h[:2] * p  # e.g. a diagnostic's scores

    h, u = jnp.array([1.0, 2.0, 3.0]), jnp.zeros(A)
    np.testing.assert_allclose(objectives.from_function(diag)(2.0, h, u), 6.0)
    np.testing.assert_allclose(objectives.from_function(diag, maximize=True)(2.0, h, u), -6.0)

    def penalty(p, h, u):
        return jnp.sum(u**2)

    total = objectives.add([objectives.from_function(diag), penalty], [0.5, 10.0])
    np.testing.assert_allclose(total(2.0, h, jnp.ones(A)), 0.5 * 6.0 + 10.0 * A)


def test_planning_for_max_entropy_raises_predicted_entropy():
    p = _decoder_params(3)
    cost = objectives.make_max_entropy(_decode)
    config = PlannerConfig(horizon=6, action_size=A, iterations=30, learning_rate=0.1)
    planner = make_planner(config, _dynamics, cost)
    h0 = jax.random.normal(jax.random.key(9), (S,))
    state, result = jax.jit(planner.plan)(p, planner.init(jnp.zeros(A)), h0)
    obj = np.asarray(result.objective)
    # objective = -(total predicted entropy), so entropy went up.
    assert obj[-1] < obj[0] - 0.05, obj
    assert np.all(np.abs(np.asarray(result.controls)) <= 1.0)
