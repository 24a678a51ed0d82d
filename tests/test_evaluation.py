"""Evaluation statistics against simulation and brute force; figures write their numbers."""

import json
import os

import numpy as np
import pytest

from preco_jax.diagnostics import evaluation, fig4, verdict


def test_bootstrap_ci_covers_known_mean_at_about_nominal_rate():
    rng = np.random.default_rng(0)
    sims, n, hits = 300, 40, 0
    for i in range(sims):
        x = rng.exponential(1.0, size=(n, 1))  # skewed; true mean 1
        _, lo, hi = evaluation.bootstrap_ci(x, np.mean, num_boot=400, seed=i)
        hits += lo[0] <= 1.0 <= hi[0]
    rate = hits / sims
    assert 0.88 <= rate <= 0.99, rate  # percentile bootstrap is slightly liberal for small n


def test_bootstrap_ci_brackets_the_estimate_per_timestep():
    x = np.random.default_rng(1).normal(size=(50, 7))
    est, lo, hi = evaluation.median_ci(x, num_boot=200)
    np.testing.assert_allclose(est, np.median(x, 0))
    assert np.all(lo <= est) and np.all(est <= hi) and lo.shape == (7,)


def test_prob_better_equals_brute_force_count_with_ties_as_half():
    rng = np.random.default_rng(2)
    b = rng.integers(0, 4, (23, 9)).astype(float)  # many ties
    d = rng.integers(0, 4, (23, 9)).astype(float)
    brute = np.zeros(9)
    for t in range(9):
        brute[t] = (
            sum(1.0 if b[n, t] < d[n, t] else 0.5 if b[n, t] == d[n, t] else 0.0 for n in range(23))
            / 23
        )
    np.testing.assert_allclose(evaluation.prob_better(b, d), brute)
    p, lo, hi = evaluation.prob_better_ci(b, d, num_boot=100)
    np.testing.assert_allclose(p, brute)
    assert np.all(lo <= p) and np.all(p <= hi)


def test_prob_better_ties_count_half():
    # Every probe at uniform: CE = ln 3 exactly for all, so neither is better.
    u = np.full((7, 4), np.log(3.0), np.float32)
    np.testing.assert_array_equal(evaluation.prob_better(u, u.copy()), 0.5)
    p, lo, hi = evaluation.prob_better_ci(u, u.copy(), num_boot=50)
    for v in (p, lo, hi):
        np.testing.assert_array_equal(v, 0.5)
    # Hand-computed mix: win, tie, loss, tie, win -> (1 + .5 + 0 + .5 + 1) / 5 = 0.6.
    b = np.array([[1.0], [2.0], [3.0], [4.0], [0.0]])
    d = np.array([[2.0], [2.0], [1.0], [4.0], [1.0]])
    assert evaluation.prob_better(b, d)[0] == 0.6
    assert evaluation.prob_better(d, b)[0] == 0.4  # the two orders sum to one


def test_prob_better_refuses_mismatched_shapes():
    with pytest.raises(ValueError, match="shapes differ"):
        evaluation.prob_better(np.zeros((3, 2)), np.zeros((3, 3)))


def test_ecdf_and_phases():
    v, f = evaluation.ecdf(np.array([3.0, 1.0, 2.0]))
    np.testing.assert_array_equal(v, [1, 2, 3])
    np.testing.assert_allclose(f, [1 / 3, 2 / 3, 1])
    phase = np.array(
        [[0, 0, 1, 2, 2, 2, 3, 0, 0], [0, 1, 1, 2, 2, 3, 3, 0, 0], [0, 0, 1, 2, 2, 2, 3, 3, 0]]
    )
    modal = evaluation.modal_phase(phase)
    np.testing.assert_array_equal(modal, [0, 0, 1, 2, 2, 2, 3, 0, 0])
    assert evaluation.phase_markers(modal) == {"open": [0, 7], "closed": [4]}


def test_summary_and_figures_write_png_and_json(tmp_path):
    rng = np.random.default_rng(3)
    n, t = 12, 9
    phase = np.tile([0, 0, 1, 2, 2, 2, 3, 0, 0], (n, 1))
    cls = np.arange(n) % 3
    results = {
        k: {
            "ce": rng.exponential(s, (n, t)),
            "correct": rng.random((n, t)) < 0.5,
            "size_se": rng.random((n, t)),
            "yaw_se": rng.random((n, t)),
        }
        for k, s in (("diagnostic", 0.5), ("mlp", 1.0), ("lstm", 0.3), ("randlstm", 1.0))
    }
    s = evaluation.summarize(results, cls, phase, num_boot=50)
    s["open_phase"] = evaluation.open_phase_summary(s)
    assert s["phase"][:3] == ["open", "open", "closing"]
    assert set(s["prob_better"]) == {"mlp", "lstm", "randlstm"}
    assert s["open_phase"]["num_open_timesteps"] == 2  # the pre-grasp open run is excluded
    assert set(s["models"]["mlp"]["by_shape"]) == {"box", "cylinder", "ellipsoid"}
    assert s["class_names"] == ["box", "cylinder", "ellipsoid"]
    assert np.isclose(s["chance"]["ce"], np.log(3)) and np.isclose(s["chance"]["accuracy"], 1 / 3)
    title = "passive, size small, seed 0"
    fig4.plot_fig4(s, str(tmp_path / "fig4.png"), title)
    fig4.plot_accuracy(s, str(tmp_path / "acc.png"), title)
    for name in ("fig4", "acc"):
        assert os.path.getsize(tmp_path / f"{name}.png") > 1000
        with open(tmp_path / f"{name}.json") as f:
            j = json.load(f)
        assert j["phase"] == s["phase"] and j["title"] == title and j["chance"] == s["chance"]
    assert not [p for p in os.listdir(tmp_path) if p.endswith(".tmp")]


def test_summarize_refuses_labels_out_of_range():
    n, t = 4, 3
    r = {
        "ce": np.ones((n, t)),
        "correct": np.ones((n, t), bool),
        "size_se": np.ones((n, t)),
        "yaw_se": np.ones((n, t)),
    }
    phase = np.zeros((n, t), int)
    with pytest.raises(ValueError, match=r"shape_class values \[3\] outside 0..2"):
        evaluation.summarize({"mlp": r}, np.array([0, 1, 2, 3]), phase, num_boot=5)
    with pytest.raises(ValueError, match="mlp ce is"):
        evaluation.summarize({"mlp": {**r, "ce": np.ones((n, t + 1))}}, np.zeros(n, int), phase, 5)


def test_open_episode_summary_uses_each_episodes_own_open_steps():
    # Episode 0 opens at t=6..8 after its grasp; episode 1 never reopens (left out); episode 2
    # is open at t=7,8. The pre-grasp open steps (t=0,1) never count.
    phase = np.array(
        [[0, 0, 1, 2, 3, 3, 0, 0, 0], [0, 1, 2, 2, 2, 3, 3, 3, 3], [0, 0, 1, 2, 2, 3, 3, 0, 0]]
    )
    mask = evaluation.open_after_grasp_mask(phase)
    np.testing.assert_array_equal(np.argwhere(mask), [[0, 6], [0, 7], [0, 8], [2, 7], [2, 8]])
    rng = np.random.default_rng(4)
    ce = {k: rng.exponential(1.0, (3, 9)) for k in ("diagnostic", "mlp", "lstm", "randlstm")}
    out = evaluation.open_episode_summary({k: {"ce": v} for k, v in ce.items()}, phase, 50)
    assert (out["num_episodes"], out["num_steps"]) == (2, 5)
    per_ep = {k: np.array([v[0, 6:].mean(), v[2, 7:].mean()]) for k, v in ce.items()}
    for k, v in per_ep.items():
        assert np.isclose(out["median_ce"][k]["median"], np.median(v))
        d = per_ep["diagnostic"]
        brute = np.mean((v < d) + 0.5 * (v == d)) if k != "diagnostic" else None
        if brute is not None:
            assert np.isclose(out["prob_better"][k]["p"], brute)


def _entry(median, lo, hi):
    return {"median": median, "lo": lo, "hi": hi}


def _open(diag, mlp, rand, lstm=(0.2, 0.15, 0.25), pb=None, n=40):
    """A hand-made ``open_episode_summary``: CIs as (median, lo, hi), P(better) as (p, lo, hi)."""
    med = {"diagnostic": diag, "mlp": mlp, "randlstm": rand, "lstm": lstm}
    out = {
        "num_episodes": n,
        "num_steps": 5 * n,
        "median_ce": {k: _entry(*v) for k, v in med.items()},
    }
    if pb is not None:
        out["prob_better"] = {
            k: dict(zip(("p", "lo", "hi"), v, strict=True)) for k, v in pb.items()
        }
    return out


def test_verdict_supports_when_diagnostic_clearly_below_mlp_and_randlstm():
    o = _open(
        (0.4, 0.35, 0.45),
        (0.9, 0.8, 1.0),
        (0.8, 0.7, 0.9),
        pb={"mlp": (0.1, 0.05, 0.15), "randlstm": (0.2, 0.1, 0.3), "lstm": (0.7, 0.6, 0.8)},
    )
    v = verdict.headline_verdict(o)
    assert v["code"] == "supports" and not v["diagnostic_at_chance"]
    assert np.isclose(v["chance"], 1.0986, atol=1e-4) and "1.099" in v["criterion"]
    assert v["comparisons"] == {
        "mlp": "diagnostic_better",
        "randlstm": "diagnostic_better",
        "lstm": "baseline_better",
    }
    assert "supports" in v["sentence"] and "0.400 [0.350, 0.450]" in v["sentence"]
    assert "0.100 [0.050, 0.150]" in v["sentence"] and "upper bound" in v["sentence"]


def test_verdict_contradicts_when_a_baseline_is_clearly_better():
    o = _open(
        (0.9, 0.8, 1.0),
        (0.4, 0.35, 0.45),
        (0.95, 0.85, 1.05),
        pb={"mlp": (0.8, 0.7, 0.9), "randlstm": (0.5, 0.4, 0.6)},
    )
    v = verdict.headline_verdict(o)
    assert v["code"] == "contradicts" and v["comparisons"]["mlp"] == "baseline_better"
    assert "MLP" in v["sentence"] and "contradicts" in v["sentence"]


def test_verdict_inconclusive_when_cis_overlap_or_p_band_reaches_half():
    v = verdict.headline_verdict(_open((0.5, 0.4, 0.75), (0.8, 0.7, 0.9), (0.9, 0.8, 1.0)))
    assert v["code"] == "inconclusive" and v["comparisons"]["mlp"] == "unclear"
    assert v["comparisons"]["randlstm"] == "diagnostic_better"
    assert "not clearly below the MLP" in v["sentence"]
    # Medians separated, but the paired P(baseline better) band reaches 0.5.
    o = _open(
        (0.4, 0.35, 0.45),
        (0.9, 0.8, 1.0),
        (0.8, 0.7, 0.9),
        pb={"mlp": (0.4, 0.3, 0.55), "randlstm": (0.2, 0.1, 0.3)},
    )
    assert verdict.headline_verdict(o)["code"] == "inconclusive"


def test_verdict_says_when_everything_is_at_chance():
    # All probes output uniform: every CE is ln 3 (float32), every comparison a tie.
    n, t = 6, 5
    phase = np.tile([0, 1, 2, 3, 0], (n, 1))
    u = np.full((n, t), np.log(3.0), np.float32)
    exact = evaluation.open_episode_summary(
        {k: {"ce": u} for k in ("diagnostic", "mlp", "lstm", "randlstm")}, phase, 50
    )
    assert exact["prob_better"]["mlp"] == {"p": 0.5, "lo": 0.5, "hi": 0.5, "tie": 1.0}
    v = verdict.headline_verdict(exact)
    assert v["code"] == "inconclusive" and v["diagnostic_at_chance"]
    assert "at chance" in v["sentence"] and "ln 3 = 1.099 nats" in v["sentence"]
    # Below both baselines, but only because they are worse than chance: still not support.
    v = verdict.headline_verdict(_open((1.09, 1.05, 1.12), (1.5, 1.4, 1.6), (1.4, 1.3, 1.5)))
    assert v["code"] == "inconclusive" and v["diagnostic_at_chance"]
    assert v["comparisons"]["mlp"] == "diagnostic_better"


def test_verdict_no_open_steps_and_bad_input():
    v = verdict.headline_verdict({"num_episodes": 0, "num_steps": 0, "median_ce": {}})
    assert v["code"] == "no_open_steps" and "1.099" in v["criterion"]
    o = _open((0.4, 0.35, 0.45), (0.9, 0.8, 1.0), (0.8, 0.7, 0.9))
    del o["median_ce"]["randlstm"]
    with pytest.raises(ValueError, match="no open-phase CE for randlstm"):
        verdict.headline_verdict(o)
    o = _open((None, 0.35, 0.45), (0.9, 0.8, 1.0), (0.8, 0.7, 0.9))  # NaN written as null
    with pytest.raises(ValueError, match="diagnostic median CE is not finite"):
        verdict.headline_verdict(o)
    with pytest.raises(ValueError, match="num_classes must be at least 2"):
        verdict.headline_verdict(o, num_classes=1)
    assert np.isclose(
        verdict.headline_verdict({"num_episodes": 0, "median_ce": {}}, num_classes=4)["chance"],
        np.log(4),
    )


def test_verdict_from_summarize_of_a_run_that_keeps_the_shape():
    # The diagnostic stays low after the grasp; the memoryless baselines return to chance.
    rng = np.random.default_rng(5)
    n, t = 30, 9
    phase = np.tile([0, 0, 1, 2, 2, 3, 0, 0, 0], (n, 1))
    after = np.arange(t) >= 6
    ce = {
        "diagnostic": np.where(after, 0.3, 0.2),
        "lstm": np.where(after, 0.2, 0.2),
        "mlp": np.where(after, 1.1, 0.2),
        "randlstm": np.where(after, 1.0, 0.2),
    }
    results = {
        k: {
            "ce": v * rng.uniform(0.8, 1.2, (n, t)),
            "correct": rng.random((n, t)) < 0.5,
            "size_se": rng.random((n, t)),
            "yaw_se": rng.random((n, t)),
        }
        for k, v in ce.items()
    }
    s = evaluation.summarize(results, np.arange(n) % 3, phase, num_boot=100)
    v = verdict.headline_verdict(s["open_exact"], len(s["class_names"]))
    assert v["code"] == "supports", v["sentence"]
    assert s["open_exact"]["num_steps"] == 3 * n


def test_window_masks_pick_exactly_the_release_and_rest_steps():
    from preco_jax.collection.policies import PHASES
    from preco_jax.diagnostics import windows

    assert [
        PHASES[k] for k in (windows.OPEN, windows.CLOSING, windows.CLOSED, windows.OPENING)
    ] == ["open", "closing", "closed", "opening"]
    o, c, k, r = 0, 1, 2, 3  # open, closing, closed, opening
    phase = np.array(
        [
            # settling from the initial pose (t=0) and the pre-grasp rest (1, 2) do not count;
            # two cycles, each release then rest.
            [r, o, o, c, k, k, r, r, o, o, c, k, r, o],
            # never settles: release until the next closing, no rest step.
            [o, c, k, r, r, c, k, r, r, r, r, r, r, r],
            # no grasp at all: neither window.
            [o, o, o, o, o, o, o, o, o, o, o, o, o, o],
            # starts closing; a momentary settle (t=4) inside the release counts as rest.
            [c, k, r, r, o, r, o, o, o, o, o, o, o, o],
        ]
    )
    m = windows.window_masks(phase)
    assert set(m) == set(windows.WINDOWS) == {"release", "rest", "closed"}
    assert m["release"].dtype == bool and m["release"].shape == phase.shape
    release = {0: [6, 7, 12], 1: [3, 4, 7, 8, 9, 10, 11, 12, 13], 2: [], 3: [2, 3, 5]}
    rest = {0: [8, 9, 13], 1: [], 2: [], 3: [4, *range(6, 14)]}
    for n in range(4):
        assert np.flatnonzero(m["release"][n]).tolist() == release[n], n
        assert np.flatnonzero(m["rest"][n]).tolist() == rest[n], n
    assert not (m["release"] & m["rest"]).any()
    assert np.flatnonzero(m["closed"][0]).tolist() == [4, 5, 11]
    assert not ((m["release"] | m["rest"]) & m["closed"]).any()
    np.testing.assert_array_equal(evaluation.open_after_grasp_mask(phase), m["rest"])
    np.testing.assert_array_equal(windows.first_grasp(phase), [3, 1, 14, 0])
    with pytest.raises(ValueError, match=r"\[N, T\]"):
        windows.window_masks(phase[0])


def test_summary_and_verdict_per_window():
    # The memoryless MLP reads the shape from the joints while the hand opens (release), and
    # loses it at rest; the diagnostic keeps it in both. So the release verdict says the MLP
    # reads it better, the rest verdict supports the claim.
    rng = np.random.default_rng(6)
    n, t = 30, 10
    phase = np.tile([0, 1, 2, 2, 3, 3, 3, 0, 0, 0], (n, 1))
    release, rest = np.arange(t) // 4 == 1, np.arange(t) >= 7
    release[6] = True
    ce = {
        "diagnostic": np.full(t, 0.3),
        "lstm": np.full(t, 0.2),
        "mlp": np.where(release, 0.05, np.where(rest, 1.1, 0.2)),
        "randlstm": np.where(rest, 1.0, 0.6),
    }
    results = {
        k: {
            "ce": v * rng.uniform(0.9, 1.1, (n, t)),
            "correct": rng.random((n, t)) < 0.5,
            "size_se": rng.random((n, t)),
            "yaw_se": rng.random((n, t)),
        }
        for k, v in ce.items()
    }
    s = evaluation.summarize(results, np.arange(n) % 3, phase, num_boot=100)
    assert set(s["windows"]) == {"release", "rest", "closed", "all"}
    assert s["open_exact"] == s["windows"]["rest"]
    assert (s["windows"]["release"]["num_steps"], s["windows"]["rest"]["num_steps"]) == (3 * n,) * 2
    per_ep = (results["mlp"]["ce"][:, 4:7]).mean(1)
    assert np.isclose(s["windows"]["release"]["median_ce"]["mlp"]["median"], np.median(per_ep))
    assert s["windows"]["release"]["prob_better"]["mlp"]["p"] == 1.0
    assert s["windows"]["rest"]["prob_better"]["mlp"]["p"] == 0.0
    v_rel = verdict.headline_verdict(s["windows"]["release"], 3, window="release")
    v_rest = verdict.headline_verdict(s["windows"]["rest"], 3, window="rest")
    assert v_rel["code"] == "contradicts" and v_rel["comparisons"]["mlp"] == "baseline_better"
    assert v_rest["code"] == "supports" and v_rest["window"] == "rest"
    assert f"{3 * n} release steps" in v_rel["sentence"]
    assert "opening after a grasp" in v_rel["criterion"]
    assert f"{3 * n} open-hand steps" in v_rest["sentence"]
    # The gate: at closed steps (t = 2, 3) the MLP (0.2) reads the shape better than the
    # diagnostic (0.3): the state does not hold all the sensors show. A clear rest result
    # stands; an unclear one says the gate failed instead of "inconclusive".
    gate = verdict.grip_gate(s["windows"]["closed"], 3)
    assert gate["code"] == "not_held" and "clearly worse than the MLP" in gate["sentence"]
    assert verdict.headline_verdict(s["windows"]["rest"], 3, gate=gate)["code"] == "supports"
    level = {
        **s["windows"]["rest"],
        "median_ce": {
            **s["windows"]["rest"]["median_ce"],
            "mlp": s["windows"]["rest"]["median_ce"]["diagnostic"],
        },
    }
    assert verdict.headline_verdict(level, 3)["code"] == "inconclusive"
    gated = verdict.headline_verdict(level, 3, gate=gate)
    assert gated["code"] == "not_held" and gated["sentence"].startswith(
        "This run cannot test the paper's claim: the PreCo state does not hold the shape"
    )
    held = {
        **s["windows"]["closed"],
        "median_ce": {
            **s["windows"]["closed"]["median_ce"],
            "mlp": s["windows"]["closed"]["median_ce"]["diagnostic"],
        },
    }
    assert verdict.grip_gate(held, 3)["code"] == "holds"
    assert verdict.grip_gate({"num_episodes": 0}, 3)["code"] == "no_steps"
    with pytest.raises(ValueError, match="window 'grasp'"):
        verdict.headline_verdict(s["windows"]["rest"], 3, window="grasp")
    with pytest.raises(ValueError, match="window 'grasp'"):
        evaluation.open_episode_summary(results, phase, 10, window="grasp")


def test_verdict_discounts_an_ordering_already_there_before_any_contact():
    # Every probe is at its prior everywhere but the grasp; the MLP's prior is worse for most
    # episodes, so at rest the diagnostic looks "better", exactly as it does before contact.
    from preco_jax.diagnostics import windows

    rng = np.random.default_rng(7)
    n, t = 60, 12
    phase = np.tile([0, 0, 0, 1, 2, 2, 3, 0, 0, 0, 0, 0], (n, 1))
    before = windows.before_grasp_mask(phase)
    assert np.flatnonzero(before[0]).tolist() == [0, 1, 2]
    assert not (before & windows.window_masks(phase)["rest"]).any()
    grasp = (phase == 1) | (phase == 2)
    prior = {
        "diagnostic": rng.uniform(1.05, 1.10, (n, 1)),
        "mlp": rng.uniform(1.06, 1.13, (n, 1)),
        "randlstm": rng.uniform(1.07, 1.14, (n, 1)),
        "lstm": np.full((n, 1), 1.1),
    }
    results = {
        k: {
            "ce": np.where(grasp, 0.1, v) + 1e-4 * rng.random((n, t)),
            "correct": rng.random((n, t)) < 0.5,
            "size_se": rng.random((n, t)),
            "yaw_se": rng.random((n, t)),
        }
        for k, v in prior.items()
    }
    s = evaluation.summarize(results, np.arange(n) % 3, phase, num_boot=200)
    rest = s["windows"]["rest"]
    assert verdict.headline_verdict(rest, 3)["code"] == "supports"  # fooled without the control
    v = verdict.headline_verdict(rest, 3, control=s["control"])
    assert v["code"] == "inconclusive", v["sentence"]
    assert v["comparisons"]["mlp"] == v["comparisons"]["randlstm"] == "prior"
    assert "before any contact" in v["sentence"] and "priors" in v["sentence"]
    # A real memory moves the ordering away from the prior: then the control lets it count.
    for k in ("mlp", "randlstm"):
        results[k]["ce"] = np.where(windows.window_masks(phase)["rest"], 1.5, results[k]["ce"])
    s = evaluation.summarize(results, np.arange(n) % 3, phase, num_boot=200)
    v = verdict.headline_verdict(s["windows"]["rest"], 3, control=s["control"])
    assert v["code"] == "supports", v["sentence"]
