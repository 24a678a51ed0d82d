"""Calibration of open-loop rollouts: intervals invert the mixture CDF, coverage is exact on
data drawn from the predictions themselves, rollouts equal step-by-step prediction."""

from statistics import NormalDist

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from preco_jax import data as data_lib
from preco_jax.config import get_preset
from preco_jax.model import mdn
from preco_jax.model.overshoot import make_overshoot
from preco_jax.model.preco import make_preco
from preco_jax.training import calibration as cal
from preco_jax.training import model_eval

CFG = get_preset("tiny", likelihood_num_components=3)  # 5 sensors, 2 actions
NAMES = ("pos_x", "pos_y", "vel_x", "vel_y", "touch")


@pytest.fixture(scope="module")
def model():
    preco = make_preco(CFG)
    nz = {
        "obs_mean": np.array([0.5, -1.0, 0.0, 0.2, 1.0], np.float32),
        "obs_std": np.array([2.0, 0.5, 1.0, 3.0, 0.7], np.float32),
        "act_mean": np.zeros(2, np.float32),
        "act_std": np.ones(2, np.float32),
    }
    return preco, jax.jit(preco.init)(jax.random.PRNGKey(3), nz)


def _dataset(xs, us):
    n, t = xs.shape[:2]
    return data_lib.Dataset(
        np.asarray(xs, np.float32), np.asarray(us, np.float32), np.zeros((n, t), bool), {}, NAMES
    )


def _random_mixture(seed, shape, k):
    rng = np.random.default_rng(seed)
    return mdn.Mixture(
        jnp.asarray(rng.normal(0, 1.5, shape + (k,)), jnp.float32),
        jnp.asarray(rng.normal(0, 2.0, shape + (k,)), jnp.float32),
        jnp.asarray(np.exp(rng.uniform(-2, 1, shape + (k,))), jnp.float32),
    )


def test_central_intervals_invert_the_mixture_cdf():
    mix = _random_mixture(0, (6, 4), 3)
    lo, hi = jax.jit(cal.central_intervals)(mix)
    assert lo.shape == hi.shape == (len(cal.LEVELS), 6, 4)
    for i, c in enumerate(cal.LEVELS):
        np.testing.assert_allclose(mdn.cdf(*mix, lo[i]), (1 - c) / 2, atol=2e-6)
        np.testing.assert_allclose(mdn.cdf(*mix, hi[i]), (1 + c) / 2, atol=2e-6)
    lo, hi = np.asarray(lo), np.asarray(hi)  # wider for larger masses
    assert np.all(np.diff(lo, axis=0) < 0) and np.all(np.diff(hi, axis=0) > 0)


def test_central_intervals_of_one_component_are_the_gaussian_closed_form():
    mu = jnp.asarray([[-3.0], [0.0], [10.0]])
    sd = jnp.asarray([[0.01], [1.0], [4.0]])
    lo, hi = cal.central_intervals(mdn.Mixture(jnp.zeros_like(mu), mu, sd))
    for i, c in enumerate(cal.LEVELS):
        z = NormalDist().inv_cdf((1 + c) / 2)
        np.testing.assert_allclose(lo[i], (mu - z * sd)[:, 0], rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(hi[i], (mu + z * sd)[:, 0], rtol=1e-5, atol=1e-5)


def test_rollout_predictions_equal_step_by_step_prediction(model):
    """The H = 100 rollouts from every start equal a Python loop of Pred and Dec from the
    filter's corrected state with the same actions; horizon 1 is the filter's prediction, and
    the NLLs are the overshooting loss's at the same (start, horizon) pairs."""
    preco, params = model
    t, h, stride = 104, 100, 2
    rng = np.random.default_rng(1)
    xs = jnp.asarray(rng.normal(0, 1, (t, 5)), jnp.float32)
    us = jnp.asarray(rng.uniform(-1, 1, (t, 2)), jnp.float32)
    c = cal.make_calibration(preco, h, stride)
    mix, targets, lp = jax.jit(c.predictions)(params, xs, us)
    starts, hh = cal.starts_and_horizon(t, h, stride)
    assert hh == h and list(starts) == [0, 2]
    assert mix.means.shape == (2, h, 5, 3) and targets.shape == lp.shape == (2, h, 5)
    h_c, h_p = jax.jit(preco.filter)(params, xs, us)
    predict, decode = jax.jit(preco.predict), jax.jit(preco.decode)
    for i, s in enumerate(starts):
        state, want = h_c[s], []
        for k in range(h):  # one step at a time, from the start's corrected state
            state = predict(params, state, us[s + k])
            want.append(decode(params, state))
        for got, w in zip(mix, zip(*want, strict=True), strict=True):
            np.testing.assert_allclose(got[i], np.stack(w), rtol=1e-4, atol=1e-5)
        np.testing.assert_array_equal(targets[i], xs[s + 1 : s + 1 + h])
        np.testing.assert_allclose(mix.means[i, 0], decode(params, h_p[s + 1]).means, atol=1e-5)
    terms = jax.jit(make_overshoot(preco, h).sequence_nll)(params, xs, us)
    np.testing.assert_allclose(-lp.mean(-1), terms.nll[starts], rtol=1e-5, atol=1e-5)


def _self_consistent_data(preco, params, c, n, t, stddev_scale, seed):
    """Episodes whose x_1..x_H are drawn from the mixtures the model predicts for them from
    its single start s = 0 (which sees only x_0 and the actions), stddevs times
    ``stddev_scale``: calibrated by construction at scale 1, the model over-confident above."""
    rng = np.random.default_rng(seed)
    x0 = jnp.asarray(rng.normal(0, 1, (n, t, 5)) * np.eye(t)[:, :1], jnp.float32)  # x_0 only
    us = jnp.asarray(rng.uniform(-1, 1, (n, t, 2)), jnp.float32)

    @jax.jit
    def draw(x, u, key):
        mix, _, _ = c.predictions(params, x, u)  # depends on x_0 only
        mix = mix._replace(stddevs=mix.stddevs * stddev_scale)
        return x.at[1:].set(mdn.sample(key, *mix)[0])

    keys = jax.random.split(jax.random.PRNGKey(seed), n)
    return _dataset(jax.vmap(draw)(x0, us, keys), us)


@pytest.fixture(scope="module")
def calibrated_and_overconfident(model):
    preco, params = model
    n, t = 400, 11
    c = cal.make_calibration(preco, horizon=t - 1, stride=t, batch_size=100)  # start 0 only
    out = []
    for scale in (1.0, 2.0):
        ds = _self_consistent_data(preco, params, c, n, t, scale, seed=int(scale))
        out.append(cal.tables(c.evaluate(params, ds), {}, NAMES)["all"])
    return n * 5, out  # predictions per horizon in "all"


def test_coverage_is_exact_on_data_drawn_from_the_predicted_mixtures(calibrated_and_overconfident):
    n, (tab, _) = calibrated_and_overconfident
    cov = tab["coverage"]["model"]  # [L, H]
    assert cov.shape == (len(cal.LEVELS), 10)
    for i, c in enumerate(cal.LEVELS):
        sd = np.sqrt(c * (1 - c) / n)  # binomial; the n draws of a horizon are independent
        assert np.all(np.abs(cov[i] - c) < 4.5 * sd), (c, cov[i])
        pooled_sd = sd / np.sqrt(cov.shape[1])
        assert abs(cov[i].mean() - c) < 4.5 * pooled_sd, (c, cov[i].mean())
    # Reliability from the PIT histogram agrees with the quantile intervals (ties aside).
    nominal = cal.reliability_levels()
    for i, c in enumerate(cal.LEVELS):
        j = int(np.argmin(np.abs(nominal - c)))
        assert abs(nominal[j] - c) < 1e-9
        np.testing.assert_allclose(tab["reliability"][:, j], cov[i], atol=2.5 / n)
    # The PIT is uniform: every bin, pooled over horizons, within 5 binomial sds.
    hist = tab["pit_hist"].sum(0)
    m, p = hist.sum(), 1 / cal.PIT_BINS
    assert np.all(np.abs(hist - m * p) < 5 * np.sqrt(m * p * (1 - p)))


def test_coverage_is_too_low_for_an_overconfident_model(calibrated_and_overconfident):
    n, (_, tab) = calibrated_and_overconfident
    cov = tab["coverage"]["model"]
    li = cal.LEVELS.index(0.9)
    assert np.all(cov[li] < 0.8), cov[li]  # 0.59 for one Gaussian at twice its stddev
    assert np.all(tab["reliability"] < 0.8 * cal.reliability_levels()[None, :])
    hist = tab["pit_hist"].sum(0)  # U-shaped: truth in the tails
    assert hist[0] + hist[-1] > 4 * (hist[19] + hist[20])


def test_baselines_score_the_same_pairs_as_a_naive_loop():
    rng = np.random.default_rng(2)
    obs = rng.normal(0, 1, (3, 9, 5)).cumsum(1)
    ds = _dataset(obs, np.zeros((3, 9, 2)))
    obs = np.asarray(ds.observations, np.float64)
    b = model_eval.fit_baselines(ds, 4, 1e-3)
    starts, h = cal.starts_and_horizon(9, 4, 2)
    assert list(starts) == [0, 2, 4] and h == 4
    got = cal.baseline_sums(b, ds, starts, h)
    z90 = NormalDist().inv_cdf(0.95)
    nll, inside = np.zeros((h, 5)), np.zeros((h, 5))
    for e in range(3):
        for s in starts:
            for k in range(1, h + 1):
                x, m, sd = obs[e, s + k], obs[e, s], b.persistence_std[k - 1]
                nll[k - 1] -= np.log(np.exp(-0.5 * ((x - m) / sd) ** 2) / np.sqrt(2 * np.pi) / sd)
                inside[k - 1] += np.abs(x - m) <= z90 * sd
    np.testing.assert_allclose(got["persistence"]["nll"], nll, rtol=1e-10)
    np.testing.assert_array_equal(got["persistence"]["inside"][cal.LEVELS.index(0.9)], inside)
    assert got["marginal"]["nll"].shape == (h, 5)


def test_summary_states_the_goal_per_group():
    h = 12
    cov = np.full((len(cal.LEVELS), h), 0.9)
    bad = cov.copy()
    bad[1, 6] = 0.84  # one horizon under 85%
    base = {
        "nll": {m: np.arange(h, dtype=float) for m in ("model", "persistence", "marginal")},
        "reliability": np.zeros((h, 19)),
        "pit_hist": np.zeros((h, 40)),
    }
    tab = {
        "pos": {**base, "dims": 2, "coverage": {"model": cov, "persistence": cov}},
        "all": {**base, "dims": 5, "coverage": {"model": bad, "persistence": cov}},
    }
    s = cal.summary(tab, h)
    assert s["table_horizons"] == [1, 10, 12]
    assert s["groups"]["pos"]["goal_met"] and not s["groups"]["all"]["goal_met"]
    assert s["groups"]["all"]["worst_horizon"] == 7
    assert s["groups"]["all"]["coverage90_min"] == 0.84
    assert s["groups"]["all"]["nll"]["model"] == [0.0, 9.0, 11.0]


def test_band_cases_pick_a_start_with_and_one_without_contact():
    contact = np.zeros((3, 20), bool)
    contact[1, 6:9] = True  # episode 0 never touches; episode 1 does from t = 6
    ds = data_lib.Dataset(np.zeros((3, 20, 5)), np.zeros((3, 20, 2)), contact, {}, NAMES)
    assert cal.band_cases(ds, 10) == [(1, 1, False), (1, 6, True), (1, 9, False)]
    assert cal.band_cases(ds, 19) == [(0, 0, False)]
    assert cal.band_cases(ds, 25) == []


def test_bad_input_is_refused_in_one_line(model):
    preco, params = model
    with pytest.raises(ValueError, match="horizon and stride must be >= 1"):
        cal.make_calibration(preco, horizon=0)
    c = cal.make_calibration(preco, 4, 2, batch_size=2)
    xs = np.zeros((2, 6, 5), np.float32)
    with pytest.raises(ValueError, match=r"must be \[N, T, 5\] and \[N, T, 2\]"):
        c.evaluate(params, _dataset(xs[..., :4], np.zeros((2, 6, 2))))
    with pytest.raises(ValueError, match="non-finite observations"):
        c.evaluate(params, _dataset(xs.copy() * np.nan, np.zeros((2, 6, 2))))
    with pytest.raises(ValueError, match="episode of >= 2 steps"):
        c.evaluate(params, _dataset(xs[:, :1], np.zeros((2, 1, 2))))
    with pytest.raises(ValueError, match="leaves no step"):
        c.bands(params, xs[0], np.zeros((6, 2)), 5, (0.5,))
