"""Linear probes: they find a linear class signal, and only a real one; the open-phase leak."""

import dataclasses

import numpy as np
import pytest

from envs.mpl_hand import sensor_names
from preco_jax import data
from preco_jax.diagnostics import linear


def _blobs(n, seed, offset=3.0, d=4, c=3):
    """``n`` points per class, class k centred at ``offset * e_k`` (plus a constant feature)."""
    rng = np.random.default_rng(seed)
    y = np.repeat(np.arange(c), n)
    x = rng.normal(size=(c * n, d))
    x[np.arange(c * n), y] += offset
    return np.concatenate([x, np.ones((c * n, 1))], 1), y


def test_probe_separates_linearly_separable_classes():
    x, y = _blobs(60, 0)
    probe = linear.fit_logistic(x, y, 3, steps=300)
    assert probe.weights.shape == (5, 3) and probe.bias.shape == (3,)
    assert np.all(np.isfinite(probe.weights))  # the constant column is not divided by 0
    x_test, y_test = _blobs(60, 1)
    ce, acc = linear.evaluate(probe, x_test, y_test)
    assert acc > 0.9 and ce < 0.35
    np.testing.assert_allclose(linear.predict_proba(probe, x_test).sum(-1), 1.0, rtol=1e-9)


def test_probe_is_at_chance_on_shuffled_labels():
    x, y = _blobs(200, 2, offset=0.0, d=10)
    x_test, y_test = _blobs(200, 3, offset=0.0, d=10)
    ce, acc = linear.evaluate(linear.fit_logistic(x, y, 3), x_test, y_test)
    assert ce == pytest.approx(np.log(3), abs=0.05)
    assert abs(acc - 1 / 3) < 0.08


def test_probe_standardises_on_its_own_fitting_set():
    # A class offset of 1e-4 on a feature centred at 100: invisible unstandardised at
    # lr 0.5, but the probe scales by the fitting set's own spread.
    x, y = _blobs(60, 4, offset=3.0)
    x = 100.0 + 1e-4 * x
    probe = linear.fit_logistic(x, y, 3, steps=300)
    assert linear.evaluate(probe, *_blobs(60, 5, offset=3.0))[1] < 0.5  # other scale
    assert linear.evaluate(probe, 100.0 + 1e-4 * _blobs(60, 5)[0], _blobs(60, 5)[1])[1] > 0.9


def test_probe_rejects_bad_labels():
    x, y = _blobs(5, 0)
    with pytest.raises(ValueError, match="0..1"):
        linear.fit_logistic(x, y, 2)
    with pytest.raises(ValueError, match=r"\[M, D\]"):
        linear.fit_logistic(x[0], y, 3)


def _grasp_like(n=12, t=30, leak=0.0, seed=0):
    """A dataset with the hand's sensors and a phase label; ``jointpos_*`` carry ``leak``
    times the shape class at every step, nothing else depends on the shape."""
    rng = np.random.default_rng(seed)
    names = sensor_names()
    cls = np.arange(n) % 3
    obs = rng.normal(size=(n, t, len(names))).astype(np.float32)
    pos = [i for i, s in enumerate(names) if s.startswith("jointpos_")]
    obs[..., pos] += leak * cls[:, None, None]
    phase = np.where(np.arange(t) % 10 < 5, 0, 2)[None].repeat(n, 0).astype(np.int32)
    return data.Dataset(observations=obs, actions=np.zeros((n, t, 13), np.float32),
                        contact=np.zeros((n, t), bool),
                        labels={"shape_class": cls.astype(np.int32), "phase": phase},
                        sensor_names=names, meta={"format_version": 1})  # fmt: skip


def test_open_phase_leak_finds_a_leaking_group_only():
    out = linear.open_phase_leak(_grasp_like(leak=2.0), steps=200)
    assert out["num_classes"] == 3 and out["chance_ce"] == pytest.approx(np.log(3))
    # t >= 10 and phase 0: steps 10-14 and 20-24 of 8 train and 4 test episodes
    assert (out["open_steps_train"], out["open_steps_test"]) == (80, 40)
    g = out["groups"]
    assert set(g) >= {"jointpos", "touch", "all"}
    assert (g["jointpos"]["dims"], g["touch"]["dims"], g["all"]["dims"]) == (22, 19, 132)
    assert g["jointpos"]["test_accuracy"] > 0.9 and g["jointpos"]["test_ce"] < 0.5
    assert g["touch"]["test_accuracy"] < 0.7  # no signal there: chance up to noise


def test_open_phase_leak_needs_the_phase_label():
    ds = _grasp_like()
    ds = dataclasses.replace(ds, labels={"shape_class": ds.labels["shape_class"]})
    with pytest.raises(data.DatasetError, match="phase"):
        linear.open_phase_leak(ds)
    with pytest.raises(data.DatasetError, match="need at least"):
        linear.open_phase_leak(_grasp_like(n=3))
