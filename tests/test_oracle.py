"""The oracle check (diagnostics/oracle.py): its windows, its label input, its comparison."""

import numpy as np
import pytest

from preco_jax import data
from preco_jax.config import get_preset
from preco_jax.diagnostics import oracle
from preco_jax.model.preco import make_preco
from preco_jax.training import model_eval
from preco_jax.training.train import train


def _pairs(mask):
    return [(int(s), int(s + k + 1)) for s, k in zip(*np.nonzero(mask), strict=True)]


def test_pair_windows_pick_the_pairs_that_start_off_contact_and_land_in_the_next_run():
    c = np.array([[0, 0, 1, 1, 0, 0, 0, 1, 0, 1]], bool)
    m = oracle.pair_windows(c, 3, min_gap=1)
    assert _pairs(m["approach"][0]) == [(0, 2), (0, 3), (1, 2), (1, 3)]
    # From the gap 4-6 into the run at 7, and from the one-step gap at 8 into the run at 9;
    # (6, 9) lands in a later run, so it is not a regrasp pair.
    assert _pairs(m["regrasp"][0]) == [(4, 7), (5, 7), (6, 7), (8, 9)]
    assert m["all"].sum() == sum(min(3, 9 - s) for s in range(10))
    # A one-step loss of touch is the same grasp once min_gap covers it: the run is 7-9.
    m2 = oracle.pair_windows(c, 3, min_gap=2)
    assert _pairs(m2["regrasp"][0]) == [(4, 7), (5, 7), (5, 8), (6, 7), (6, 8), (6, 9)]
    assert not (m["approach"] & m["regrasp"]).any()
    with pytest.raises(ValueError, match=r"contact must be \[N, T\]"):
        oracle.pair_windows(c[0], 3)


def _label_decides_the_future(n=64, t=16, seed=0):
    """x_t is noise until the first contact at step 6; then sensor 0 holds a level set by
    the label (-1, 0, 1) while in contact (6-8 and 12-15); a 3-step gap lies between."""
    rng = np.random.default_rng(seed)
    cls = rng.integers(0, 3, n).astype(np.int32)
    contact = np.zeros((n, t), bool)
    contact[:, 6:9] = contact[:, 12:] = True
    obs = rng.normal(0, 0.05, (n, t, 2))
    obs[..., 0] += np.where(contact, (cls - 1.0)[:, None], 0.0)
    obs[..., 1] += contact
    ds = data.Dataset(
        observations=obs.astype(np.float32),
        actions=rng.normal(0, 1, (n, t, 1)).astype(np.float32),
        contact=contact,
        labels={"shape_class": cls},
        sensor_names=("level_x", "touch_x"),
        meta={"format_version": data.FORMAT_VERSION},
    )
    return data.validate(ds)


def test_with_label_appends_a_one_hot_to_every_action():
    ds = _label_decides_the_future(n=6, t=5)
    out = oracle.with_label(ds)
    assert out.actions.shape == (6, 5, 4)
    np.testing.assert_array_equal(out.actions[..., :1], ds.actions)
    np.testing.assert_array_equal(out.actions[:, 3, 1:], np.eye(3)[ds.labels["shape_class"]])
    assert np.all(out.actions[..., 1:].sum(-1) == 1)
    assert oracle.oracle_config(get_preset("tiny")).action_size == 2 + 3
    bad = data.Dataset(
        ds.observations,
        ds.actions,
        ds.contact,
        {"shape_class": ds.labels["shape_class"] + 3},
        ds.sensor_names,
    )
    with pytest.raises(ValueError, match="shape_class must be"):
        oracle.with_label(bad)


def test_the_oracle_reads_the_label_where_it_decides_the_future(tmp_path):
    train_ds, test_ds = data.split(_label_decides_the_future(), 0.25, seed=0)
    cfg = get_preset("tiny", observation_size=2, action_size=1, num_overshoot_steps=4)
    plain, orc = make_preco(cfg), make_preco(oracle.oracle_config(cfg))
    kw = dict(num_steps=60, checkpoint_every=60, eval_every=60, log_every=60, log=lambda s: None)
    p = train(plain, train_ds, test_ds, str(tmp_path / "plain"), **kw).seed_params(0)
    o = train(
        orc, oracle.with_label(train_ds), oracle.with_label(test_ds), str(tmp_path / "oracle"), **kw
    ).seed_params(0)
    r = oracle.compare((plain, p), (orc, o), test_ds, num_boot=200, min_gap=2)
    approach = r["windows"]["approach"]
    assert approach["pairs"] == test_ds.num_episodes * sum(
        6 <= s + k <= 8 for s in range(6) for k in range(1, 5)
    )
    # Before the first contact only the label tells the level the grasp will read.
    level = approach["groups"]["level"]
    assert level["gain"] > 0.5 and level["gain_lo"] > 0.2, level
    assert abs(approach["groups"]["touch"]["gain"]) < level["gain"] / 3
    # The 'all' window is the overshooting loss's pairs: its plain NLL is the evaluator's.
    ev = model_eval.make_evaluator(plain, 8)(p, test_ds)
    counts = [(test_ds.episode_length - k) * test_ds.num_episodes for k in range(1, 5)]
    expected = np.dot(ev["nll_per_horizon"], counts) / sum(counts)
    np.testing.assert_allclose(r["windows"]["all"]["groups"]["all"]["plain"], expected, rtol=1e-4)
    assert r["windows"]["all"]["share"] == 1.0
    # The excess is read against the two models' all-pairs difference.
    every = r["windows"]["all"]["groups"]
    for g in ("level", "all"):
        v = approach["groups"][g]
        assert v["excess"] == pytest.approx(v["gain"] - every[g]["gain"])
        assert v["excess_lo"] <= v["excess"] <= v["excess_hi"]
    assert every["all"]["excess"] == pytest.approx(0.0, abs=1e-12)
    regrasp = r["windows"]["regrasp"]
    assert oracle.memory_bound(r) == pytest.approx(
        regrasp["groups"]["all"]["excess"] * regrasp["share"]
    )


def _record(excess, lo, hi, share=0.1):
    group = {
        "dims": 1,
        "plain": 0.0,
        "oracle": 0.0,
        "gain": excess,
        "gain_lo": lo,
        "gain_hi": hi,
        "excess": excess,
        "excess_lo": lo,
        "excess_hi": hi,
    }
    window = {"pairs": 10, "share": share, "episodes": 2, "groups": {"all": group}}
    return {"windows": {"approach": window, "regrasp": window, "all": {**window, "share": 1.0}}}


def test_the_reading_across_seeds_needs_every_seed_to_agree():
    from preco_jax.passive.model_report import oracle_across_seeds

    assert "reward remembering" in oracle_across_seeds([_record(0.1, 0.05, 0.2)] * 3)
    assert "no sign" in oracle_across_seeds([_record(-0.1, -0.2, -0.05)] * 2)
    mixed = oracle_across_seeds([_record(0.1, 0.05, 0.2), _record(-0.1, -0.2, -0.05)])
    assert "seeds disagree" in mixed and "0.0000 +- 0.0100" in mixed  # bound = excess x share
    assert oracle_across_seeds([_record(0.1, 0.05, 0.2)]) == ""
