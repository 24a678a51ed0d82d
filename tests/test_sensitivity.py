"""The probes' positive control (diagnostics/sensitivity.py): a planted code of known strength."""

import numpy as np
import pytest

from preco_jax import data
from preco_jax.diagnostics import linear, sensitivity, suite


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


def test_plant_adds_the_class_code_along_one_whitened_axis():
    # Correlated features and a constant one: neighbouring classes end `strength` apart in
    # the features' Mahalanobis metric, and the constant feature gets none of the code.
    rng = np.random.default_rng(0)
    t = rng.normal(size=(4000, 2))
    x = np.stack([2 * t[:, 0], 2 * t[:, 0] + 0.1 * t[:, 1], t[:, 1], np.ones(4000)], 1)
    cov = sensitivity.covariance(x)
    axis = sensitivity.code_axis(cov, seed=1)
    out = sensitivity.plant(np.zeros((3, 4)), np.array([0, 1, 2]), 0.5, axis, 3)
    np.testing.assert_allclose(out[0], -0.5 * axis)
    np.testing.assert_allclose(out[1], 0.0)
    np.testing.assert_allclose(out[2], 0.5 * axis)
    step = out[1] - out[0]
    assert abs(step[3]) < 1e-9
    assert np.isclose(step @ np.linalg.pinv(cov) @ step, 0.25, rtol=1e-6)
    with pytest.raises(ValueError, match=r"must be \[M, F\], \[M\] and \[F\]"):
        sensitivity.plant(np.zeros((3, 4)), np.array([0, 1]), 0.5, axis, 3)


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
    strong = sensitivity.measure(
        fit, tr2[:2], te2, 3, strengths=(4 * s.mde_strength,), num_boot=300, seed=7
    )
    faint = sensitivity.measure(
        fit, tr2[:2], te2, 3, strengths=(s.mde_strength / 5,), num_boot=300, seed=7
    )
    assert strong.detected == [True] and strong.effect[0] > s.mde
    assert faint.detected == [False] and faint.effect[0] < s.mde
    assert sensitivity.describe(s).startswith(f"MDE {s.mde:.3f} nats")


def test_bad_strengths_are_refused():
    fit = linear.linear_fitter(3, l2=1.0, steps=10)
    tr, te = _features(9, steps=2), _features(6, steps=2, seed=1)
    with pytest.raises(ValueError, match="positive and increasing"):
        sensitivity.measure(fit, tr[:2], te, 3, strengths=(0.5, 0.1))


@pytest.fixture(scope="module")
def collected(env):
    """90 scripted grasps of 200 steps on C MuJoCo (seed 0)."""
    from preco_jax.collection import collect

    return collect.collect_chunk(env, "grasp", "mujoco", 0, 0, 90, 200)


def test_the_sensor_group_reader_finds_the_shape_left_in_the_resting_hand(collected):
    """On collected grasps the hand at rest still holds a trace of the last grasp in its
    servo positions and forces (the pose the servos settle to): the reader of the sensor
    group chosen on the training split finds it on held-out episodes, where a reader of
    all 132 sensors, at the l2 its cross-validation picks, stays at chance."""
    from preco_jax.diagnostics.windows import window_masks

    tr, te = data.split(collected, 1 / 3, 0)
    split = [
        linear.masked_steps(
            d.observations, d.labels["shape_class"], window_masks(d.labels["phase"])["rest"]
        )
        for d in (tr, te)
    ]
    groups = {g: i for g, i in linear.sensor_groups(collected.sensor_names).items() if g != "all"}
    group, cv = linear.best_group(split[0], groups, 3, steps=300)
    assert group in ("actuatorpos", "actuatorfrc", "jointpos") and set(cv) == set(groups)
    r = linear.masked_probe_from_steps(
        *(linear.select_columns(s, groups[group]) for s in split), 3, 300, linear.L2_GRID
    )
    assert r["ce"] < r["chance"]["test_split_ce"] - 0.08 and r["accuracy"] > 0.45


def _suite_settings():
    from preco_jax.diagnostics import probes, suite

    config = probes.ProbeConfig(hidden_size=32, batch_size=16, learning_rate=3e-3)
    return suite.ProbeSettings(
        config, steps=200, chunk=200, eval_every=50, val_fraction=0.2, num_boot=300
    )


def _half(ds, first, settings):
    """``(inputs, fit, val, test)`` of the 45 episodes from ``first``: the suite's splits."""
    from preco_jax.diagnostics import suite

    tr, te = data.split(ds.select(np.arange(first, first + 45)), 1 / 3, 0)
    fit, val = suite.fit_val_split(tr, settings, 0)
    return suite.probe_inputs(None, None, fit, settings), fit, val, te


def test_the_mlp_baseline_standardised_at_rest_reads_the_shape_left_in_the_resting_hand(collected):
    """With its inputs standardised on the rest steps, the memoryless MLP reads the trace of
    the last grasp that the resting hand keeps (30 training episodes, 15 test): below the
    test split's chance in every bootstrap resample. Standardised over whole episodes, the
    trace is ~1e-3 of each input's spread and the same probe stays at chance."""
    settings = _suite_settings()
    s = suite.measure_learned(
        "mlp", *_half(collected, 0, settings), "rest", settings, strengths=(1.0,), num_boot=300
    )
    assert s.base_p_detect >= 0.95 and s.base_ce < s.chance - 0.08, s


def test_the_mlp_baseline_reads_a_planted_code_at_rest_above_its_stated_sensitivity_not_below(
    collected,
):
    """The MLP baseline's positive control at rest under the suite's budget rule (inputs
    standardised per window, the checkpoint chosen on validation episodes' rest steps). The
    labels are drawn at random, independent of the object, so the hand's own trace of the
    shape tells nothing of them and the planted code is the only signal. Measured on half
    the episodes, the sensitivity predicts what the same probe reads from the other half: a
    code 4x the detected strength is read there, one a fifth of it is not."""
    import dataclasses

    settings = _suite_settings()
    labels = np.random.default_rng(11).permutation(np.arange(collected.num_episodes) % 3)
    relabelled = dataclasses.replace(
        collected, labels={**collected.labels, "shape_class": labels.astype(np.int32)}
    )
    s = suite.measure_learned(
        "mlp", *_half(relabelled, 0, settings), "rest", settings, num_boot=300
    )
    assert s.base_p_detect < 0.95 and s.mde is not None and s.mde > 0, s
    assert not any(s.detected[: s.strengths.index(s.mde_strength)])
    check = suite.measure_learned(
        "mlp",
        *_half(relabelled, 45, settings),
        "rest",
        settings,
        num_boot=300,
        seed=3,
        strengths=(s.mde_strength / 5, 4 * s.mde_strength),
    )
    assert check.detected == [False, True], (s, check)
