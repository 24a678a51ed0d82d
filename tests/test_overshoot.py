"""Overshooting loss against a naive double loop over start times and horizons."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.flatten_util import ravel_pytree

from preco_jax import overrides
from preco_jax.config import ConfigError, get_preset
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


# Subsampled starts (config.overshoot_starts): T_S = 20 steps, so 19 starts with a future.
T_S = 20


@pytest.fixture(scope="module")
def long_setup():
    """The tiny model (K = 4) on 2 episodes of ``T_S`` steps whose scale drifts over time,
    so starts score differently and a wrongly weighted estimate would be biased."""
    cfg = get_preset("tiny", observation_size=D, action_size=A, num_overshoot_steps=4)
    preco = make_preco(cfg)
    rng = np.random.default_rng(4)
    drift = np.linspace(0.3, 3.0, T_S)[None, :, None]
    xs = jnp.asarray(rng.normal(0.0, 1.0, (2, T_S, D)) * drift, jnp.float32)
    us = jnp.asarray(rng.uniform(-1, 1, (2, T_S, A)), jnp.float32)
    params = jax.jit(preco.init)(jax.random.PRNGKey(1))
    return preco, params, xs, us


def _with_starts(preco, m):
    return make_overshoot(make_preco(dataclasses.replace(preco.config, overshoot_starts=m)))


def test_subsampled_loss_with_every_start_equals_full_loss(long_setup):
    """M = T-1 draws every start with a future (strata of one, weight 1) through the
    subsampling path; M >= T takes the full path; no key gives the full loss for any M."""
    preco, params, xs, us = long_setup
    full_loss, full = jax.jit(make_overshoot(preco).loss)(params, xs, us)
    key = jax.random.PRNGKey(7)
    for m, rtol in ((T_S - 1, 1e-6), (T_S + 3, 0.0)):
        loss, metrics = jax.jit(_with_starts(preco, m).loss)(params, xs, us, key)
        np.testing.assert_allclose(loss, full_loss, rtol=rtol)
        np.testing.assert_allclose(metrics["nll_sum"], full["nll_sum"], rtol=max(rtol, 1e-6))
        np.testing.assert_array_equal(metrics["count"], full["count"])
        np.testing.assert_array_equal(metrics["prior_count"], full["prior_count"])
    loss, _ = jax.jit(_with_starts(preco, 3).loss)(params, xs, us)  # evaluation: no key
    np.testing.assert_array_equal(loss, full_loss)


def test_subsampled_loss_and_gradient_are_unbiased(long_setup):
    """3 of 19 starts per episode: over 1000 keys the mean loss, per-horizon sums and
    gradient (4 random projections of it) equal the full ones within 4 standard errors.

    Power: the mean sum over starts has a standard error of ~0.4% here, so weights too
    large by T/(T-1) (strata over all T starts) would miss by ~14 standard errors. Without
    remat, which changes nothing (tested above) but compile time.
    """
    preco, params, xs, us = long_setup
    preco = make_preco(dataclasses.replace(preco.config, remat=False))
    n = 1000
    sub = _with_starts(preco, 3)
    full_grad_fn = jax.value_and_grad(make_overshoot(preco).loss, has_aux=True)
    (full_loss, full), full_grad = jax.jit(full_grad_fn)(params, xs, us)
    flat_full = ravel_pytree(full_grad)[0]
    proj = jnp.asarray(np.random.default_rng(5).normal(size=(flat_full.size, 4)), jnp.float32)

    @jax.jit
    def draws(keys):
        def one(key):
            (loss, metrics), grad = jax.value_and_grad(sub.loss, has_aux=True)(params, xs, us, key)
            return loss, metrics["nll_sum"], ravel_pytree(grad)[0] @ proj

        return jax.vmap(one)(keys)

    losses, nll_sums, grads = draws(jax.random.split(jax.random.PRNGKey(0), n))

    def check(samples, want, name):
        samples, want = np.asarray(samples, np.float64), np.asarray(want, np.float64)
        se = samples.std(0, ddof=1) / np.sqrt(n)
        assert np.all(se > 0), name  # the draws vary: the comparison means something
        z = np.abs(samples.mean(0) - want) / se
        assert np.all(z < 4), (name, z)

    check(losses, full_loss, "loss")
    check(nll_sums, full["nll_sum"], "nll_sum")
    check(grads, flat_full @ proj, "grad projections")


def test_subsampled_loss_depends_on_the_key_deterministically(long_setup):
    preco, params, xs, us = long_setup
    loss_fn = jax.jit(_with_starts(preco, 3).loss)
    k1, k2 = jax.random.PRNGKey(1), jax.random.PRNGKey(2)
    l1, l1_again, l2 = (loss_fn(params, xs, us, k)[0] for k in (k1, k1, k2))
    np.testing.assert_array_equal(l1, l1_again)
    assert float(l1) != float(l2)


def test_train_step_draws_per_seed_and_step(setup):
    """``step_fn`` keys the draw on (state.rng, state.step): equal states give equal steps,
    other step indices other draws (the key reaches the loss)."""
    from preco_jax.training import program

    preco, params, xs, us = setup
    preco = make_preco(dataclasses.replace(preco.config, overshoot_starts=2))
    zero = jnp.int32(0)
    state = program.TrainState(
        params=params,
        opt_state=program.make_optimizer(preco.config).init(params),
        step=zero,
        rng=jax.random.PRNGKey(3),
        epoch=zero,
        position=zero,
    )
    step = jax.jit(program.step_fn(preco))
    # 2 of the 4 starts with a future, one from each half: 4 possible draws, so look at several.
    losses = [
        float(step(state.replace(step=jnp.int32(i)), xs, us)[1]["loss"]) for i in (0, 0, 1, 2, 3)
    ]
    assert losses[0] == losses[1] and len(set(losses[1:])) > 1


def test_overshoot_starts_is_validated():
    assert get_preset("tiny", overshoot_starts=None).overshoot_starts is None
    assert get_preset("tiny", overshoot_starts=3).overshoot_starts == 3
    for bad in (0, -2, 1.5, True):
        with pytest.raises(ConfigError, match="overshoot_starts"):
            get_preset("tiny", overshoot_starts=bad)
    tiny = get_preset("tiny", overshoot_starts=3)
    assert overrides.apply(tiny, ["overshoot_starts=none"]).overshoot_starts is None
    assert overrides.apply(tiny, ["overshoot_starts=5"]).overshoot_starts == 5
