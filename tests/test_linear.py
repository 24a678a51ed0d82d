"""Linear probes: they find a linear class signal, and only a real one; the open-phase leak."""

import dataclasses

import numpy as np
import pytest

from envs.mpl_hand import sensor_names
from preco_jax import data
from preco_jax.diagnostics import linear, sensitivity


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
    return data.Dataset(
        observations=obs,
        actions=np.zeros((n, t, 13), np.float32),
        contact=np.zeros((n, t), bool),
        labels={"shape_class": cls.astype(np.int32), "phase": phase},
        sensor_names=names,
        meta={"format_version": 1},
    )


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


def _planted(n, seed, t=20, f=4, code=1e-2, noise=1e-3, swing=3.0):
    """Features ``[n, t, f]`` swinging widely (sd ``swing``) except at masked steps 12..17,
    where the first three carry a one-hot class code of size ``code`` in tiny noise."""
    rng = np.random.default_rng(seed)
    cls = np.arange(n) % 3
    mask = np.zeros((n, t), bool)
    mask[:, 12:18] = True
    x = swing * rng.normal(size=(n, t, f))
    rest = noise * rng.normal(size=(n, t, f))
    rest[..., :3] += code * np.eye(3)[cls][:, None, :]
    return np.where(mask[..., None], rest, x), cls, mask


def test_masked_probe_recovers_a_tiny_code_that_all_step_standardising_loses():
    r = linear.masked_probe(*_planted(60, 0), *_planted(30, 1), 3, steps=300)
    assert (r["dims"], r["train_steps"], r["test_steps"]) == (4, 360, 180)
    assert r["chance"] == {
        "ce": pytest.approx(np.log(3)),
        "accuracy": pytest.approx(1 / 3),
        "test_split_ce": pytest.approx(np.log(3)),
    }
    assert r["ce"] < 0.1 and r["accuracy"] > 0.95  # far below chance
    # Standardised by the all-step spread (sd ~ 3), the code is ~0.003 sd: the probe's
    # weights cannot grow enough under the same steps and l2, so it stays near chance.
    assert r["ce_all_std"] > 1.0 > 10 * r["ce"]


def test_masked_probe_is_at_chance_on_noise():
    rng = np.random.default_rng(2)
    split = [
        (rng.normal(size=(60, 20, 4)), np.arange(60) % 3, rng.random((60, 20)) < 0.5)
        for _ in range(2)
    ]
    r = linear.masked_probe(*split[0], *split[1], 3, steps=300)
    assert r["ce"] == pytest.approx(np.log(3), abs=0.05) and abs(r["accuracy"] - 1 / 3) < 0.08


def test_masked_steps_in_batches_match_the_whole_array():
    x, cls, mask = _planted(10, 3)
    whole = linear.masked_steps(x, cls, mask, batch=100)
    parts = linear.masked_steps(lambda a, b: x[a:b], cls, mask, batch=3)
    for u, v in zip(whole, parts, strict=True):
        np.testing.assert_allclose(u, v, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(whole.all_mean, x.reshape(-1, 4).mean(0), atol=1e-12)
    np.testing.assert_allclose(whole.all_std, x.reshape(-1, 4).std(0), rtol=1e-9)
    np.testing.assert_array_equal(whole.labels, np.repeat(cls, 6))
    np.testing.assert_array_equal(whole.episodes, np.repeat(np.arange(10), 6))
    with pytest.raises(ValueError, match="need both"):
        linear.masked_probe(x, cls, mask, x, cls, np.zeros_like(mask), 3)
    with pytest.raises(ValueError, match="pass both mean and scale"):
        linear.fit_logistic(x[mask], np.repeat(cls, 6), 3, mean=np.zeros(4))


def _episode_identity(n, seed, t=10, f=30):
    """Each episode's steps sit near an episode-specific random point; the class is drawn
    independently of it, so a probe can only memorise episodes, never read the class."""
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, 1, f)) + 0.05 * rng.normal(size=(n, t, f))
    return x, rng.integers(0, 3, n), np.ones((n, t), bool)


def test_cross_validation_as_one_batch_equals_one_fit_per_l2_fold_and_group():
    rng = np.random.default_rng(0)
    ep = np.repeat(np.arange(30), 20)
    y = ep % 3
    x = rng.normal(size=(600, 6)) * [1.0, 2.0, 0.01, 5.0, 1.0, 0.0] + [0, 0, 100.0, 0, 0, 3.0]
    x[:, 0] += 0.3 * y
    grid, steps = (1e-2, 1.0, 100.0), 30
    fold = linear._episode_folds(ep, 3, seed=0)

    def by_fit(cols, **stats):
        cv = {}
        for l2 in grid:
            held = 0.0
            for f in range(3):
                fit = fold != f
                p = linear.fit_logistic(x[fit][:, cols], y[fit], 3, steps, l2, **stats)
                held += linear.evaluate(p, x[~fit][:, cols], y[~fit])[0] * (~fit).sum()
            cv[str(l2)] = held / len(x)
        return cv

    for stats in ({}, {"mean": x.mean(0), "scale": x.std(0)}):
        best, cv = linear.choose_l2(x, y, ep, 3, grid, steps, seed=0, **stats)
        want = by_fit(list(range(6)), **stats)
        assert cv == pytest.approx(want, rel=1e-5) and best == min(grid, key=lambda v: want[str(v)])
    steps_ = linear.MaskedSteps(x, y, x.mean(0), x.std(0), ep)
    groups = {"a": [0, 1], "b": [2, 3, 5]}
    name, cv = linear.best_group(steps_, groups, 3, steps, grid, seed=0)
    want = {g: min(by_fit(c).values()) for g, c in groups.items()}
    assert cv == pytest.approx(want, rel=1e-5) and name == "a"


def test_cross_validated_l2_keeps_a_probe_that_memorises_episodes_at_chance():
    train, test = _episode_identity(24, 0), _episode_identity(60, 1)
    fixed = linear.masked_probe(*train, *test, 3, steps=300, l2=1e-3)
    chosen = linear.masked_probe(*train, *test, 3, steps=300, l2=linear.L2_GRID)
    assert fixed["ce"] > np.log(3) + 0.3  # overconfident on new episodes
    assert chosen["l2"] >= 1.0 and set(chosen["cv_ce"]) == {str(v) for v in linear.L2_GRID}
    assert chosen["ce"] < np.log(3) + 0.1
    # Where the class really is in the features, the choice keeps the fit sharp.
    code = linear.masked_probe(*_planted(60, 0), *_planted(30, 1), 3, steps=300, l2=linear.L2_GRID)
    assert code["l2"] <= 0.1 and code["ce"] < 0.2


def test_passive_linear_probe_reads_states_and_sensors_at_rest():
    import jax

    from preco_jax.config import get_preset
    from preco_jax.model.preco import make_preco

    cfg = get_preset("tiny")
    preco = make_preco(cfg)
    params = preco.init(jax.random.PRNGKey(0))
    d, a, t = cfg.observation_size, cfg.action_size, 12

    def ds(n, seed):
        rng = np.random.default_rng(seed)
        cls = np.arange(n) % 3
        phase = np.tile([0, 0, 1, 2, 2, 3, 3, 0, 0, 0, 0, 0], (n, 1)).astype(np.int32)
        obs = rng.normal(size=(n, t, d)).astype(np.float32)
        obs[:, 7:, :3] += 4.0 * np.eye(3, dtype=np.float32)[cls][:, None]  # a leak at rest
        return data.Dataset(
            observations=obs,
            actions=rng.normal(size=(n, t, a)).astype(np.float32),
            contact=np.zeros((n, t), bool),
            labels={"shape_class": cls.astype(np.int32), "phase": phase},
            sensor_names=tuple(f"{'ab'[i > 2]}_{i}" for i in range(d)),
            meta={"format_version": 1},
        )

    out = linear.passive_linear_probe(
        preco, params, ds(24, 0), ds(12, 1), steps=200, batch_episodes=5
    )
    assert out["window"] == "rest" and out["num_classes"] == 3
    assert (out["train_steps"], out["test_steps"]) == (24 * 5, 12 * 5)
    f = out["features"]
    assert set(f) == {"preco_state", "preco_state_pca", "sensors", "sensor_group"}
    assert f["preco_state_pca"]["group"] in f["preco_state_pca"]["group_cv_ce"]
    # The leak is in the three 'a' sensors: the group chosen on the training split.
    assert f["sensor_group"]["group"] == "a" and f["sensor_group"]["dims"] == 3
    assert set(f["sensor_group"]["group_cv_ce"]) == {"a", "b"}
    assert f["preco_state"]["dims"] == cfg.state_size and f["sensors"]["dims"] == d
    assert f["sensors"]["ce"] < 0.5 and f["sensors"]["accuracy"] > 0.9
    assert all(np.isfinite(v[k]) for v in f.values() for k in ("ce", "ce_all_std"))
    # The positive control: the leak's own features already beat chance; random PreCo
    # states carry no code, so theirs is what a null result there could have seen.
    sens = f["sensors"]["sensitivity"]
    assert sens["base_ce"] < sens["chance"] and sens["base_p_detect"] == 1.0
    assert out["chance"]["test_split_ce"] == pytest.approx(np.log(3))
    state_sens = f["preco_state"]["sensitivity"]
    assert state_sens["detected"][-1] and state_sens["strengths"] == list(sensitivity.STRENGTHS)
    rel = linear.passive_linear_probe(preco, params, ds(24, 0), ds(12, 1), "release", steps=10)
    assert (rel["train_steps"], rel["test_steps"]) == (24 * 2, 12 * 2)
    cell = linear.passive_linear_probe(
        preco, params, ds(24, 0), ds(12, 1), steps=10, state="predicted_cell"
    )
    assert cell["features"]["preco_state"]["dims"] == cfg.preco_hidden_size
    with pytest.raises(ValueError, match="window 'grasp'"):
        linear.passive_linear_probe(preco, params, ds(6, 0), ds(6, 1), "grasp")


def test_the_principal_component_reader_gathers_a_code_spread_over_many_units():
    """A class code on two latent factors loaded onto all 128 features, under unit noise
    per feature: the projections of both splits use the training rows' basis (the training
    projections are uncorrelated, in decreasing variance), and the reader of the leading
    components chosen by cross-validation reads the shape on held-out episodes."""
    rng = np.random.default_rng(0)
    load = rng.normal(size=(2, 128))

    def split(n, seed):
        r = np.random.default_rng(seed)
        cls = np.arange(n) % 3
        z = r.normal(size=(n, 6, 2)) + 0.8 * np.stack([cls - 1, (cls == 1) * 1.0], -1)[:, None]
        rows = (z @ load + r.normal(size=(n, 6, 128))).reshape(-1, 128)
        return linear.MaskedSteps(
            rows, np.repeat(cls, 6), rows.mean(0), rows.std(0), np.repeat(np.arange(n), 6)
        )

    train, test = split(60, 1), split(30, 2)
    p_train, p_test = linear.principal_steps(train, test, 8)
    cov = np.cov(p_train.rows.T)
    assert p_train.rows.shape == (360, 8) and p_test.rows.shape == (180, 8)
    assert np.allclose(cov - np.diag(np.diag(cov)), 0, atol=1e-6) and np.all(
        np.diff(np.diag(cov)) <= 1e-9
    )
    dims = {f"pc{k}": list(range(k)) for k in (2, 4, 8)}
    group, _ = linear.best_group(p_train, dims, 3, steps=200)
    r = linear.masked_probe_from_steps(
        *(linear.select_columns(s, dims[group]) for s in (p_train, p_test)), 3, 200, linear.L2_GRID
    )
    assert r["ce"] < r["chance"]["test_split_ce"] - 0.15, (group, r["ce"])


def _numpy_descent(z, y, c, steps, l2, lr=0.5):
    """The fit as plain float64 numpy, unpadded: the reference for the compiled descent."""
    w, b, onehot = np.zeros((z.shape[1], c)), np.zeros(c), np.eye(c)[y]
    for _ in range(steps):
        logits = z @ w + b
        p = np.exp(logits - logits.max(1, keepdims=True))
        g = p / p.sum(1, keepdims=True) - onehot
        w = (w - lr * (z.T @ g / len(z))) / (1.0 + lr * l2)
        b = b - lr * g.mean(0)
    return w, b


@pytest.mark.parametrize("m, d", [(37, 3), (600, 6), (5000, 33)])
def test_the_compiled_padded_descent_is_the_float64_fit(m, d):
    rng = np.random.default_rng(m)
    y = rng.integers(0, 3, m)
    z = rng.normal(size=(m, d)) + 0.5 * y[:, None] * (np.arange(d) == 0)
    l2s = (1e-3, 1.0, 1000.0)
    w, b = linear._fit_standardised(z, y, 3, 60, l2s, 0.5)
    for i, l2 in enumerate(l2s):
        w_ref, b_ref = _numpy_descent(z, y, 3, 60, l2)
        np.testing.assert_allclose(w[i], w_ref, rtol=1e-4, atol=1e-6)
        np.testing.assert_allclose(b[i], b_ref, rtol=1e-4, atol=1e-6)
