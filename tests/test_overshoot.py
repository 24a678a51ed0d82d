"""Overshooting loss against a naive double loop over start times and horizons."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from preco_jax.config import get_preset
from preco_jax.model.overshoot import make_overshoot
from preco_jax.model.preco import make_preco

D, A, T = 3, 2, 5


def _setup():
    cfg = get_preset("tiny", observation_size=D, action_size=A, num_overshoot_steps=3)
    preco = make_preco(cfg)
    rng = np.random.default_rng(0)
    xs = jnp.asarray(rng.normal(0.5, 1.5, (2, T, D)), jnp.float32)
    us = jnp.asarray(rng.uniform(-1, 1, (2, T, A)), jnp.float32)
    nz = {
        "obs_mean": np.full(D, 0.5, np.float32),
        "obs_std": np.full(D, 1.5, np.float32),
        "act_mean": np.zeros(A, np.float32),
        "act_std": np.ones(A, np.float32),
    }
    params = jax.jit(preco.init)(jax.random.PRNGKey(0), nz)
    return preco, params, xs, us


@pytest.fixture(scope="module")
def setup():
    return _setup()


def _naive(preco, params, xs, us, k):
    """Python loops: filter by hand, then from every start s, every horizon 1..k inside T."""
    correct, predict = jax.jit(preco.correct), jax.jit(preco.predict)
    log_prob = jax.jit(preco.log_prob)
    total, count = 0.0, 0
    per_h_sum, per_h_n = np.zeros(k), np.zeros(k)
    for b in range(xs.shape[0]):
        h = preco.initial_state(params)
        total += -float(jnp.mean(log_prob(params, h, xs[b, 0])))  # prior term for x_0
        count += 1
        h_c = []
        for t in range(T):
            h = correct(params, h, xs[b, t])
            h_c.append(h)
            h = predict(params, h, us[b, t])
        for s in range(T):
            h = h_c[s]
            for j in range(1, k + 1):
                if s + j > T - 1:
                    break  # past the end of the episode: masked
                h = predict(params, h, us[b, s + j - 1])
                nll = -float(jnp.mean(log_prob(params, h, xs[b, s + j])))
                total += nll
                count += 1
                per_h_sum[j - 1] += nll
                per_h_n[j - 1] += 1
    with np.errstate(invalid="ignore"):
        return total / count, per_h_sum / per_h_n, per_h_n


@pytest.mark.parametrize("k", [3, 7])  # 7 > T - 1: the deepest horizons have no valid pair
def test_loss_equals_naive_loop_with_end_masking(setup, k):
    preco, params, xs, us = setup
    overshoot = make_overshoot(preco, num_overshoot_steps=k)
    loss, metrics = jax.jit(overshoot.loss)(params, xs, us)
    want_loss, want_per_h, want_n = _naive(preco, params, xs, us, k)
    np.testing.assert_allclose(loss, want_loss, rtol=1e-5)
    np.testing.assert_allclose(metrics["count"], want_n)
    valid_h = want_n > 0
    np.testing.assert_allclose(metrics["nll_per_horizon"][valid_h], want_per_h[valid_h], rtol=1e-5)
    assert np.all(np.isnan(np.asarray(metrics["nll_per_horizon"])[~valid_h]))
    terms = overshoot.sequence_nll(params, xs[0], us[0])
    s, j = np.meshgrid(np.arange(T), np.arange(1, k + 1), indexing="ij")
    np.testing.assert_array_equal(terms.valid, s + j <= T - 1)


def test_last_action_and_padding_get_no_gradient(setup):
    """u_{T-1} has no recorded consequence: a leak past the mask would give it a gradient."""
    preco, params, xs, us = setup
    overshoot = make_overshoot(preco)
    g_u = jax.jit(jax.grad(lambda u: overshoot.loss(params, xs, u)[0]))(us)
    np.testing.assert_array_equal(g_u[:, T - 1], 0.0)
    assert np.all(np.abs(g_u[:, : T - 1]).sum(-1) > 0)


def test_remat_changes_gradients_not_at_all_and_memory_down():
    """Same loss and gradients with and without jax.checkpoint; less stored for backward."""
    base = get_preset("tiny", observation_size=12, action_size=A, num_overshoot_steps=8)
    rng = np.random.default_rng(1)
    xs = jnp.asarray(rng.normal(size=(2, 20, 12)), jnp.float32)
    us = jnp.asarray(rng.uniform(-1, 1, (2, 20, A)), jnp.float32)
    params = jax.jit(make_preco(base).init)(jax.random.PRNGKey(0))
    out = []
    for remat in (True, False):
        preco = make_preco(dataclasses.replace(base, remat=remat))
        f = jax.jit(jax.value_and_grad(make_overshoot(preco).loss, has_aux=True))
        c = f.lower(params, xs, us).compile()
        out.append((c.memory_analysis(), *c(params, xs, us)))
    (m1, (l1, _), g1), (m2, (l2, _), g2) = out
    np.testing.assert_allclose(l1, l2, rtol=1e-6)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6), g1, g2)
    if m1 is not None and m2 is not None:  # the CPU backend reports it
        assert m1.temp_size_in_bytes < 0.6 * m2.temp_size_in_bytes
    # The gradient reaches every part of the model.
    for name, sub in g1["net"].items():
        assert sum(float(jnp.abs(v).sum()) for v in jax.tree.leaves(sub)) > 0, name


def test_gradients_match_finite_differences_in_float64():
    """Reverse-mode gradient of the overshooting loss against central differences, float64.

    Every bias is moved off flax's zero init first: with h0 = 0 the prior term evaluates the
    decoder's ReLUs exactly at their kink, where autodiff takes relu'(0) = 0 and central
    differences see 1/2 (that alone made the check fail at the init point). The remat path
    is checked (the tiny preset's default); the test above equates it with the plain one.
    """
    preco, params, xs, us = _setup()
    assert preco.config.remat
    with jax.enable_x64(True):
        rng = np.random.default_rng(3)
        net = jax.tree.map(
            lambda v: jnp.asarray(v, jnp.float64) + 0.1 * rng.normal(size=v.shape), params["net"]
        )
        nz = jax.tree.map(lambda v: jnp.asarray(v, jnp.float64), params["normalizer"])
        xs64, us64 = jnp.asarray(xs, jnp.float64), jnp.asarray(us, jnp.float64)
        overshoot = make_overshoot(preco, num_overshoot_steps=3)

        @jax.jit
        def loss(net, xs, us):
            return overshoot.loss({"net": net, "normalizer": nz}, xs, us)[0]

        assert loss(net, xs64, us64).dtype == jnp.float64
        jax.test_util.check_grads(
            loss, (net, xs64, us64), order=1, modes=["rev"], atol=1e-6, rtol=1e-6, eps=1e-6
        )


def test_scan_unroll_changes_nothing_but_speed(setup):
    """Unrolled scans (filter, rollout, overshoot) give the same loss, gradients and rollout;
    3 does not divide T = 5 or K = 3 + 4, so the remainder iterations are exercised too."""
    preco, params, xs, us = setup
    unrolled = make_preco(dataclasses.replace(preco.config, scan_unroll=3))
    out = []
    for p in (preco, unrolled):
        f = jax.jit(jax.value_and_grad(make_overshoot(p, 7).loss, has_aux=True))
        (loss, _), grads = f(params, xs, us)
        roll = jax.jit(p.rollout)(params, p.filter(params, xs[0], us[0])[0][0], us[0])
        out.append((loss, grads, roll))
    (l1, g1, r1), (l2, g2, r2) = out
    np.testing.assert_allclose(l1, l2, rtol=1e-6)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7), g1, g2)
    np.testing.assert_allclose(r1, r2, rtol=1e-5, atol=1e-6)
