"""Evaluation statistics against simulation and brute force; figures write their numbers."""

import json
import os

import numpy as np

from preco_jax.diagnostics import evaluation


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


def test_prob_better_equals_brute_force_count():
    rng = np.random.default_rng(2)
    b = rng.integers(0, 4, (23, 9)).astype(float)  # ties included: they do not count
    d = rng.integers(0, 4, (23, 9)).astype(float)
    brute = np.zeros(9)
    for t in range(9):
        brute[t] = sum(1 for n in range(23) if b[n, t] < d[n, t]) / 23
    np.testing.assert_array_equal(evaluation.prob_better(b, d), brute)
    p, lo, hi = evaluation.prob_better_ci(b, d, num_boot=100)
    np.testing.assert_array_equal(p, brute)
    assert np.all(lo <= p) and np.all(p <= hi)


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
        k: {"ce": rng.exponential(s, (n, t)), "correct": rng.random((n, t)) < 0.5,
            "size_se": rng.random((n, t)), "yaw_se": rng.random((n, t))}
        for k, s in (("diagnostic", 0.5), ("mlp", 1.0), ("lstm", 0.3), ("randlstm", 1.0))
    }  # fmt: skip
    s = evaluation.summarize(results, cls, phase, num_boot=50)
    s["open_phase"] = evaluation.open_phase_summary(s)
    assert s["phase"][:3] == ["open", "open", "closing"]
    assert set(s["prob_better"]) == {"mlp", "lstm", "randlstm"}
    assert s["open_phase"]["num_open_timesteps"] == 2  # the pre-grasp open run is excluded
    assert set(s["models"]["mlp"]["by_shape"]) == {"box", "cylinder", "ellipsoid"}
    evaluation.plot_fig4(s, str(tmp_path / "fig4.png"))
    evaluation.plot_accuracy(s, str(tmp_path / "acc.png"))
    for name in ("fig4", "acc"):
        assert os.path.getsize(tmp_path / f"{name}.png") > 1000
        with open(tmp_path / f"{name}.json") as f:
            assert json.load(f)["phase"] == s["phase"]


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
        brute = np.mean(v < per_ep["diagnostic"]) if k != "diagnostic" else None
        if brute is not None:
            assert np.isclose(out["prob_better"][k]["p"], brute)
