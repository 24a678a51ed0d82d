"""The turntable reader's positive control: a planted orientation code is found above the
stated sensitivity and not far below it."""

import numpy as np
import pytest

from preco_jax.diagnostics import angle_sensitivity


def _features(n, seed, radius=0.0, dims=20):
    """Noise features of ``n`` episodes at uniform angles; ``radius`` (in the features'
    standard deviations) puts a real code of the angle into two of them."""
    rng = np.random.default_rng(seed)
    theta = rng.uniform(0, 2 * np.pi, n)
    x = rng.normal(size=(n, dims))
    x[:, 3] += radius * np.cos(theta)
    x[:, 7] += radius * np.sin(theta)
    return x, theta


def test_a_code_is_found_above_the_stated_sensitivity_and_not_far_below():
    m = angle_sensitivity.measure(_features(300, 0), _features(150, 1), num_boot=300)
    assert m["chance_deg"] == pytest.approx(90.0, abs=8.0)  # uniform angles
    assert m["base_p_detect"] < 0.95  # noise holds no code
    assert m["detected"] == sorted(m["detected"]) and m["detected"][-1]  # monotone, found
    s = m["mde_strength"]
    assert m["mde_deg"] == pytest.approx(m["chance_deg"] - m["error_deg"][m["strengths"].index(s)])
    for radius, found in ((2 * s, True), (s / 4, False)):  # a code of the features' own
        r = angle_sensitivity.measure(
            _features(300, 2, radius), _features(150, 3, radius), strengths=(1.0,), num_boot=300
        )
        assert (r["base_p_detect"] >= 0.95) == found, (radius, r["base_p_detect"])


def test_bad_inputs_are_named():
    x, theta = _features(20, 0)
    with pytest.raises(ValueError, match=r"\[N, F\]"):
        angle_sensitivity.fit_reader(x[0], theta)
    with pytest.raises(ValueError, match="increasing"):
        angle_sensitivity.measure((x, theta), (x, theta), strengths=(0.5, 0.1))


def test_the_code_lies_where_the_features_vary_at_their_own_scale():
    # Two features that move together, one of their own and a constant: a unit code is one
    # standard deviation of their variation in the whitened space, none of it on the constant.
    rng = np.random.default_rng(0)
    t = rng.normal(size=(5000, 2))
    x = np.stack([3 * t[:, 0], 3 * t[:, 0] + 0.01 * t[:, 1], t[:, 1], np.ones(5000)], 1)
    a, b = angle_sensitivity.code_axes(x, seed=1)
    assert abs(a[3]) < 1e-9 and abs(b[3]) < 1e-9
    prec = np.linalg.pinv(np.cov(x, rowvar=False))  # Mahalanobis metric of the features
    np.testing.assert_allclose([a @ prec @ a, b @ prec @ b, a @ prec @ b], [1, 1, 0], atol=1e-6)
    with pytest.raises(ValueError, match="fewer than 2 directions"):
        angle_sensitivity.code_axes(np.stack([t[:, 0], 2 * t[:, 0]], 1), seed=0)
