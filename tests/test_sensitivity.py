"""The probes' positive control (diagnostics/sensitivity.py): a planted code of known strength."""

import numpy as np
import pytest

from preco_jax.diagnostics import linear, sensitivity


def _features(n_episodes, steps=12, dims=8, seed=0):
    """Rows with no class signal: each episode a random offset plus small step noise (so
    the rows of one episode are near copies, as at rest), and a class per episode."""
    rng = np.random.default_rng(seed)
    cls = np.arange(n_episodes) % 3
    offset = rng.normal(size=(n_episodes, 1, dims))
    rows = (offset + 0.3 * rng.normal(size=(n_episodes, steps, dims))).reshape(-1, dims)
    labels = np.repeat(cls, steps)
    episodes = np.repeat(np.arange(n_episodes), steps)
    return rows, labels, episodes


def test_plant_adds_the_class_code_along_one_direction_in_units_of_the_spread():
    rows = np.zeros((3, 4))
    u = sensitivity.direction(4, seed=1)
    scale = np.array([1.0, 2.0, 3.0, 4.0])
    out = sensitivity.plant(rows, np.array([0, 1, 2]), 0.5, scale, u, 3)
    np.testing.assert_allclose(out[0], -0.5 * u * scale)
    np.testing.assert_allclose(out[1], 0.0)
    np.testing.assert_allclose(out[2], 0.5 * u * scale)
    assert np.isclose(np.linalg.norm(u), 1.0)
    with pytest.raises(ValueError, match=r"must be \[M, F\], \[M\] and \[F\]"):
        sensitivity.plant(rows, np.array([0, 1]), 0.5, scale, u, 3)


def test_the_stated_sensitivity_holds_on_features_it_was_not_measured_on():
    """The MDE measured on one set of null features predicts what the same probe sees on
    another: a code 4x the detected strength is found there, one a fifth of it is not."""
    fit = linear.linear_fitter(3, l2=1.0, steps=300)
    tr, te = _features(60, seed=0), _features(45, seed=1)
    s = sensitivity.measure(fit, tr[:2], te, 3, num_boot=300, seed=0)
    assert s.mde is not None and s.mde > 0 and s.mde_strength in s.strengths
    i = s.strengths.index(s.mde_strength)
    assert not any(s.detected[:i]) and s.p_detect[-1] == 1.0 and s.effect[-1] >= s.mde
    # Other features, another direction: detection at the measured strength's neighbours.
    tr2, te2 = _features(60, seed=2), _features(45, seed=3)
    strong = sensitivity.measure(fit, tr2[:2], te2, 3, strengths=(4 * s.mde_strength,),
                                 num_boot=300, seed=7)  # fmt: skip
    faint = sensitivity.measure(fit, tr2[:2], te2, 3, strengths=(s.mde_strength / 5,),
                                num_boot=300, seed=7)  # fmt: skip
    assert strong.detected == [True] and strong.effect[0] > s.mde
    assert faint.detected == [False] and faint.effect[0] < s.mde
    assert sensitivity.describe(s).startswith(f"MDE {s.mde:.3f} nats")


def test_bad_strengths_are_refused():
    fit = linear.linear_fitter(3, l2=1.0, steps=10)
    tr, te = _features(9, steps=2), _features(6, steps=2, seed=1)
    with pytest.raises(ValueError, match="positive and increasing"):
        sensitivity.measure(fit, tr[:2], te, 3, strengths=(0.5, 0.1))
