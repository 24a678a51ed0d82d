"""PreCo model: filtering order, rollouts, normalisation, presets."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from preco_jax.config import ConfigError, PreCoConfig, get_preset
from preco_jax.model import mdn
from preco_jax.model.preco import compute_normalizer, make_preco

CFG = get_preset("tiny", observation_size=3, action_size=2, likelihood_num_components=3)
T = 6


@pytest.fixture(scope="module")
def model():
    preco = make_preco(CFG)
    rng = np.random.default_rng(0)
    xs = rng.normal(1.0, 2.0, (T, 3)).astype(np.float32)
    us = rng.uniform(-1, 1, (T, 2)).astype(np.float32)
    nz = {
        "obs_mean": np.array([1.0, -2.0, 0.5], np.float32),
        "obs_std": np.array([2.0, 0.5, 3.0], np.float32),
        "act_mean": np.array([0.1, -0.1], np.float32),
        "act_std": np.array([0.5, 2.0], np.float32),
    }
    params = jax.jit(preco.init)(jax.random.PRNGKey(1), nz)
    return preco, params, jnp.asarray(xs), jnp.asarray(us)


def test_filter_equals_python_loop_of_correct_then_predict(model):
    preco, params, xs, us = model
    h_c, h_p = jax.jit(preco.filter)(params, xs, us)
    assert h_c.shape == h_p.shape == (T, CFG.state_size) == (T, 2 * CFG.preco_hidden_size)
    h = preco.initial_state(params)
    correct, predict = jax.jit(preco.correct), jax.jit(preco.predict)
    for t in range(T):
        np.testing.assert_allclose(h_p[t], h, atol=1e-6)
        h = correct(params, h, xs[t])
        np.testing.assert_allclose(h_c[t], h, atol=1e-6)
        h = predict(params, h, us[t])


def test_filter_order_is_causal(model):
    """h_predicted[t] (which Dec turns into the prediction of x_t) must not see x_t or u_t."""
    preco, params, xs, us = model
    h_c, h_p = preco.filter(params, xs, us)
    t = 3
    h_c2, h_p2 = preco.filter(params, xs.at[t].add(5.0), us.at[t].add(0.7))
    np.testing.assert_array_equal(h_p2[: t + 1], h_p[: t + 1])
    np.testing.assert_array_equal(h_c2[:t], h_c[:t])
    assert not np.allclose(h_c2[t], h_c[t])  # the corrector does see x_t
    assert not np.allclose(h_p2[t + 1], h_p[t + 1])  # and u_t reaches the next prediction


def test_rollout_equals_repeated_predict_and_continues_the_filter(model):
    preco, params, xs, us = model
    h_c, h_p = preco.filter(params, xs, us)
    s, k = 1, 4
    hs = jax.jit(preco.rollout)(params, h_c[s], us[s : s + k])
    assert hs.shape == (k, CFG.state_size)
    h, predict = h_c[s], jax.jit(preco.predict)
    for i in range(k):
        h = predict(params, h, us[s + i])
        np.testing.assert_allclose(hs[i], h, atol=1e-6)
    # One step from the corrected state is the filter's next prediction state.
    np.testing.assert_allclose(hs[0], h_p[s + 1], atol=1e-6)


def test_vmapped_filter_equals_looped(model):
    preco, params, xs, us = model
    xb = jnp.stack([xs, xs * 0.5, xs + 1.0])
    ub = jnp.stack([us, -us, us * 0.2])
    h_c, _ = jax.jit(jax.vmap(preco.filter, in_axes=(None, 0, 0)))(params, xb, ub)
    for b in range(3):  # unjitted, unbatched
        np.testing.assert_allclose(h_c[b], preco.filter(params, xb[b], ub[b])[0], atol=1e-6)


def test_decode_shapes_floor_and_log_prob_consistency(model):
    preco, params, xs, us = model
    h_c, _ = preco.filter(params, xs, us)
    mix = preco.decode(params, h_c[2])
    assert isinstance(mix, mdn.Mixture)
    for a in mix:
        assert a.shape == (3, 3)
    floor = CFG.min_stddev * params["normalizer"]["obs_std"][:, None]
    assert np.all(mix.stddevs >= floor * (1 - 1e-6))
    np.testing.assert_allclose(
        preco.log_prob(params, h_c[2], xs[3]), mdn.log_prob(*mix, xs[3]), rtol=1e-5, atol=1e-5
    )


def test_affine_rescaling_of_data_and_statistics_rescales_predictions(model):
    """Data x -> a x + b (a > 0, per dim) with statistics fitted to it: same hidden states,
    predictions in the new units (means a mu + b, stddevs a sigma)."""
    preco, params, xs, us = model
    a_x, b_x = jnp.array([3.0, 0.1, 20.0]), jnp.array([10.0, -1.0, 0.5])
    a_u, b_u = jnp.array([4.0, 0.25]), jnp.array([-1.0, 2.0])
    nz = params["normalizer"]
    scaled = preco.set_normalizer(
        params,
        a_x * nz["obs_mean"] + b_x,
        a_x * nz["obs_std"],
        a_u * nz["act_mean"] + b_u,
        a_u * nz["act_std"],
    )
    xs2, us2 = a_x * xs + b_x, a_u * us + b_u
    h_c, h_p = preco.filter(params, xs, us)
    h_c2, h_p2 = preco.filter(scaled, xs2, us2)
    np.testing.assert_allclose(h_c2, h_c, atol=1e-5)
    np.testing.assert_allclose(h_p2, h_p, atol=1e-5)
    mix, mix2 = preco.decode(params, h_p[4]), preco.decode(scaled, h_p2[4])
    np.testing.assert_allclose(
        mix2.means, a_x[:, None] * mix.means + b_x[:, None], rtol=1e-5, atol=1e-4
    )
    np.testing.assert_allclose(mix2.stddevs, a_x[:, None] * mix.stddevs, rtol=1e-5)
    np.testing.assert_allclose(mix2.logits, mix.logits, atol=1e-5)
    # Densities transform with the Jacobian: log p2(x2) = log p(x) - log a.
    np.testing.assert_allclose(
        preco.log_prob(scaled, h_p2[4], xs2[4]),
        preco.log_prob(params, h_p[4], xs[4]) - jnp.log(a_x),
        atol=1e-4,
    )
    # Without refitting the statistics the model is NOT invariant (normalisation is inside).
    h_c3, _ = preco.filter(params, xs2, us2)
    assert not np.allclose(h_c3, h_c, atol=1e-3)


def test_normalizer_gets_no_gradient(model):
    preco, params, xs, us = model

    def f(p):
        hc, hp = preco.filter(p, xs, us)
        return jnp.sum(jax.vmap(preco.log_prob, in_axes=(None, 0, 0))(p, hp, xs))

    g = jax.jit(jax.grad(f))(params)
    for leaf in jax.tree.leaves(g["normalizer"]):
        np.testing.assert_array_equal(leaf, 0.0)
    assert float(sum(jnp.sum(jnp.abs(v)) for v in jax.tree.leaves(g["net"]))) > 0


def test_compute_normalizer_handles_constant_channels():
    obs = np.zeros((2, 5, 3), np.float32)
    obs[..., 0] = np.arange(10).reshape(2, 5)
    act = np.ones((2, 5, 2), np.float32)
    nz = compute_normalizer(obs, act)
    np.testing.assert_allclose(nz["obs_mean"], [4.5, 0, 0])
    np.testing.assert_allclose(nz["obs_std"], [np.std(np.arange(10)), 1.0, 1.0], rtol=1e-6)
    np.testing.assert_allclose(nz["act_std"], [1.0, 1.0])


PAPER_TABLE = {
    # field: (passive, active, shadow), from Appendix D Table 2.
    "control_embed_depth": (1, 1, 0),
    "control_embed_hidden_size": (128, 128, 48),
    "control_embed_size": (128, 128, 48),
    "sensor_embed_depth": (1, 1, 2),
    "sensor_embed_hidden_size": (128, 128, 31),
    "sensor_embed_size": (128, 128, 31),
    "preco_hidden_size": (128, 128, 34),
    "mean_depth": (1, 1, 2),
    "mean_hidden_size": (128, 128, 52),
    "stddev_depth": (1, 1, 2),
    "stddev_hidden_size": (128, 128, 122),
    "likelihood_mixture_depth": (1, 1, 2),
    "likelihood_mixture_hidden_size": (128, 128, 60),
    "likelihood_num_components": (2, 2, 2),
    "adam_learning_rate": (0.00025, 0.000436490726736, 0.00195542112406),
    "num_overshoot_steps": (30, 30, 20),
}


def test_presets_equal_paper_table():
    for i, name in enumerate(("passive", "active", "shadow")):
        cfg = get_preset(name)
        for field, values in PAPER_TABLE.items():
            assert getattr(cfg, field) == values[i], (name, field)
    assert get_preset("passive").observation_size == 132
    assert get_preset("passive").action_size == 13
    assert get_preset("passive", batch_size=7).batch_size == 7
    with pytest.raises(ConfigError, match="unknown preset"):
        get_preset("huge")
    with pytest.raises(ConfigError, match="mean_depth"):
        get_preset("tiny", mean_depth=-1)
    with pytest.raises(ConfigError, match="unknown config field"):
        get_preset("tiny", hidden=3)
    with pytest.raises(dataclasses.FrozenInstanceError):
        get_preset("tiny").batch_size = 3
    hash(get_preset("passive"))  # static config for jit


def test_mlp_depth_semantics_of_fig11():
    """Depth d = d hidden layers then the output layer; depth 0 = one linear map."""
    cfg = get_preset("shadow")
    params = jax.eval_shape(make_preco(cfg).init, jax.random.PRNGKey(0))["net"]
    assert sorted(params["control_embed"]) == ["out"]  # control_embed_depth 0
    assert params["control_embed"]["out"]["kernel"].shape == (20, 48)
    assert sorted(params["sensor_embed"]) == ["hidden_0", "hidden_1", "out"]
    assert params["sensor_embed"]["hidden_0"]["kernel"].shape == (49, 31)
    assert params["stddev_head"]["hidden_1"]["kernel"].shape == (122, 122)
    assert params["mean_head"]["out"]["kernel"].shape == (52, 49 * 2)
    assert isinstance(cfg, PreCoConfig) and cfg.state_size == 68
