"""Fig. 5 evaluation of data collection strategies and the Section 6.4 behaviours.

Two random models (A, B) of a small ``active``-preset PreCo plan on the one-shape hand: one
compiled closed loop serves every model and objective (``planning.switchable_cost``), so the
file pays one MJX compile. 40 steps, so the hand reaches the target and rewards are not all
zero. The statistics are checked on synthetic numbers, where the answer is known.
"""

import json
import os
from html import unescape

import jax
import numpy as np
import pytest

import envs
from preco_jax.active import stats
from preco_jax.active.behaviours import OBJECTIVES, behaviours, behaviours_section, verdict
from preco_jax.active.evaluate import (
    EvalConfig,
    ModelEntry,
    evaluate,
    finding,
    summarize,
    write_report,
)
from preco_jax.active.planning import (
    episode_stats,
    objective_params,
    plan_episodes,
    switchable_cost,
)
from preco_jax.config import get_preset
from preco_jax.control import mpc_run
from preco_jax.control.planner import PlannerConfig
from preco_jax.diagnostics.evaluation import bootstrap_ci
from preco_jax.model.preco import make_preco

SMALL = {
    f"{k}_hidden_size": 16
    for k in ("control_embed", "sensor_embed", "preco", "mean", "stddev", "likelihood_mixture")
}
SMALL.update(control_embed_size=16, sensor_embed_size=16)
CONFIG = EvalConfig(
    num_episodes=3, num_steps=40, planner=PlannerConfig(horizon=3, iterations=1), num_boot=200
)
IDENTITY = {"env_steps": 1000, "learner": {"batch_size": 16}}


@pytest.fixture(scope="module")
def setup():
    env = envs.make("mpl_hand", shape_classes=(0,))
    model = make_preco(get_preset("active", **SMALL))
    return env, model, model.init(jax.random.PRNGKey(0)), model.init(jax.random.PRNGKey(1))


@pytest.fixture(scope="module")
def evaluated(setup):
    env, model, a, b = setup
    # IndNoise holds the same two models as AxEnt; CorNoise is B again.
    entries = [
        ModelEntry(s, seed, model, p, IDENTITY)
        for s, seed, p in (
            ("AxEnt", 0, a),
            ("AxEnt", 1, b),
            ("IndNoise", 0, a),
            ("IndNoise", 1, b),
            ("CorNoise", 0, b),
        )
    ]
    logs = []
    return evaluate(entries, CONFIG, env, logs.append), logs


@pytest.fixture(scope="module")
def behaved(setup, tmp_path_factory):
    env, model, a, _ = setup
    out, logs = str(tmp_path_factory.mktemp("behaviours")), []
    return behaviours(model, a, env, CONFIG, out, logs.append), out, logs


def _per_seed(result, strategy):
    return {
        s["seed"]: np.asarray(s["reward_per_episode"], float)
        for s in result["strategies"][strategy]["per_seed"]
    }


# ------------------------------------------------------------------ statistics, synthetic


def test_hierarchical_ci_with_one_seed_is_the_episode_ci():
    x = np.random.default_rng(0).normal(5.0, 2.0, 40)
    est, lo, hi = stats.hierarchical_ci([x], num_boot=4000)
    e_est, e_lo, e_hi = bootstrap_ci(x, np.mean, 4000)
    width = e_hi - e_lo
    assert est == pytest.approx(e_est) and lo < est < hi
    assert abs(lo - e_lo) < 0.1 * width and abs(hi - e_hi) < 0.1 * width


def test_hierarchical_ci_widens_with_the_spread_between_seeds():
    rng = np.random.default_rng(1)
    groups = [rng.normal(m, 1.0, 20) for m in (0.0, 10.0, 20.0, 5.0)]
    est, lo, hi = stats.hierarchical_ci(groups, num_boot=2000)
    _, e_lo, e_hi = stats.mean_ci(np.concatenate(groups), 2000)
    assert est == pytest.approx(np.concatenate(groups).mean()) and lo < est < hi
    assert hi - lo > 3 * (e_hi - e_lo)  # the seed level dominates the spread
    with pytest.raises(ValueError, match="non-empty 1-D finite"):
        stats.hierarchical_ci([groups[0], np.array([])], 10)


def test_prob_better_is_a_paired_count_with_ties_half_and_dropped_pairs_left_out():
    rng = np.random.default_rng(2)
    a = rng.integers(0, 3, (2, 9)).astype(float)
    b = rng.integers(0, 3, (3, 9)).astype(float)
    a[0, 4] = b[1, 2] = np.nan
    wins = n = 0
    for i in range(2):
        for j in range(3):
            for k in range(9):
                if np.isfinite(a[i, k]) and np.isfinite(b[j, k]):
                    wins += 1.0 if a[i, k] > b[j, k] else 0.5 if a[i, k] == b[j, k] else 0.0
                    n += 1
    p, lo, hi, count = stats.prob_better(a, b, 300)
    assert p == pytest.approx(wins / n) and count == n and lo <= p <= hi
    assert stats.prob_better(a, a, 50)[:3] == (0.5, 0.5, 0.5)
    assert stats.prob_better(b + 10, b, 50)[0] == 1.0


def _runs(means, n=12, seeds=2, sd=1.0):
    rng = np.random.default_rng(3)
    return {
        k: [{"seed": s, "reward_per_episode": rng.normal(m, sd, n)} for s in range(seeds)]
        for k, m in means.items()
    }


def test_summarize_drops_unstable_episodes_and_counts_them():
    runs = _runs({"AxEnt": 5.0, "IndNoise": 1.0, "CorNoise": 1.0})
    runs["AxEnt"][1]["reward_per_episode"][[0, 3]] = np.nan
    scripted = np.r_[np.full(11, 4.0), np.nan]
    out = summarize(runs, scripted, 200)
    ax = out["strategies"]["AxEnt"]
    pooled = np.concatenate([r["reward_per_episode"] for r in runs["AxEnt"]])
    assert ax["num_dropped"] == 2 and ax["num_episodes"] == 22
    assert ax["mean"] == pytest.approx(np.nanmean(pooled))
    assert [s["num_dropped"] for s in ax["per_seed"]] == [0, 2]
    assert out["scripted"]["num_dropped"] == 1 and out["scripted"]["mean"] == 4.0
    assert out["prob_axent_better"]["scripted"]["num_pairs"] == 2 * 11 - 2
    assert list(out["strategies"]) == ["AxEnt", "IndNoise", "CorNoise"]  # the paper's order


def test_summarize_states_how_many_seeds_the_observed_differences_need():
    runs = _runs({"AxEnt": 5.0, "IndNoise": 1.0, "CorNoise": 4.5}, seeds=3, sd=2.0)
    runs["AxEnt"][0]["reward_per_episode"][2] = np.nan  # an unstable seed leaves the components
    p = summarize(runs, np.full(12, 1.0), 100)["power"]
    assert p["episodes"] == [12, 50, 200] and p["components"]["AxEnt"]["num_seeds"] == 2
    small, close = p["against"]["IndNoise"]["seeds"], p["against"]["CorNoise"]["seeds"]
    assert len(small) == 3 and small == sorted(small, reverse=True)
    assert close[0] is None or close[0] > small[0]  # a smaller difference needs more seeds
    assert (
        summarize(_runs({"IndNoise": 1.0, "CorNoise": 2.0}), np.full(12, 1.0), 50)["power"] is None
    )


@pytest.mark.parametrize(
    "means, code, words",
    [
        ({"AxEnt": 9.0, "IndNoise": 1.0, "CorNoise": 2.0}, "holds", "supports"),
        ({"AxEnt": 1.0, "IndNoise": 9.0, "CorNoise": 1.0}, "contradicted", "contradicts"),
        ({"AxEnt": 1.0, "IndNoise": 1.0, "CorNoise": 9.0}, "contradicted", "contradicts"),
        ({"AxEnt": 5.0, "IndNoise": 1.0, "CorNoise": 5.0}, "inconclusive", "inconclusive"),
        ({"AxEnt": 5.0, "IndNoise": 1.0}, "untestable", "cannot test"),
    ],
)
def test_finding_reads_the_seed_intervals(means, code, words):
    out = summarize(_runs(means, sd=0.3), np.full(12, 1.0), 200)
    f = finding(out)
    assert f["code"] == code and words in f["sentence"]
    one_seed = summarize(_runs(means, seeds=1, sd=0.3), np.full(12, 1.0), 200)
    if code != "untestable":
        assert "single training seed" in finding(one_seed)["sentence"]


def test_finding_counts_the_spread_between_training_seeds():
    # AxEnt's two seeds earn 4 and 8: above the baselines' 5 over episodes, not over seeds.
    runs = _runs({"AxEnt": 0.0, "IndNoise": 5.0, "CorNoise": 5.0}, sd=0.1)
    for run, m in zip(runs["AxEnt"], (4.0, 8.0), strict=True):
        run["reward_per_episode"] = run["reward_per_episode"] + m
    out = summarize(runs, np.full(12, 1.0), 500)
    ax, ind = out["strategies"]["AxEnt"], out["strategies"]["IndNoise"]
    assert stats.compare(ax["ci_episodes"], ind["ci_episodes"]) == "above"
    assert out["finding"]["code"] == "inconclusive"


def test_behaviour_verdict_wants_ordered_non_overlapping_intervals():
    def result(c, r):
        return {
            "objectives": {
                o: {
                    "contact_rate": {"mean": c[i], "ci": [c[i] - 0.05, c[i] + 0.05]},
                    "reward": {"mean": r[i], "ci": [r[i] - 1, r[i] + 1]},
                }
                for i, o in enumerate(OBJECTIVES)
            }
        }

    # OBJECTIVES order: max_entropy, min_entropy, max_fingertip
    assert verdict(result([0.5, 0.1, 0.8], [3.0, 0.0, 9.0]))["code"] == "agrees"
    assert verdict(result([0.1, 0.5, 0.8], [3.0, 0.0, 9.0]))["code"] == "disagrees"
    v = verdict(result([0.5, 0.48, 0.8], [3.0, 0.0, 9.0]))
    assert v["code"] == "inconclusive" and "max_entropy 0.50 [0.45, 0.55] overlaps" in v["sentence"]
    missing = result([0.5, 0.1, 0.8], [3.0, 0.0, 9.0])
    missing["objectives"]["min_entropy"]["contact_rate"] = {"mean": None, "ci": [None, None]}
    assert verdict(missing)["code"] == "inconclusive"


# ------------------------------------------------------------------ evaluate, MJX


@pytest.mark.parametrize("objective", OBJECTIVES)
def test_switchable_cost_is_each_objective_with_its_gradient(setup, objective):
    _, model, a, _ = setup
    # Jitted: op-by-op, the gradient of the decoder's mixture takes seconds.
    cost = jax.jit(jax.value_and_grad(switchable_cost(model), 1))
    own = jax.jit(jax.value_and_grad(mpc_run._objective(objective, model), 1))
    rng = np.random.default_rng(4)
    h = jax.numpy.asarray(rng.normal(0, 1, model.config.state_size), jax.numpy.float32)
    u = jax.numpy.zeros(model.config.action_size)
    p = objective_params(a, objective)
    (c, g), (c_own, g_own) = cost(p, h, u), own(a, h, u)
    np.testing.assert_allclose(c, c_own, rtol=1e-6)
    np.testing.assert_allclose(g, g_own, rtol=1e-5, atol=1e-7)
    assert np.abs(g).max() > 0  # the objective depends on h
    with pytest.raises(ValueError, match="objective must be one of"):
        objective_params(a, "max_reward")


def test_identity_mismatch_is_refused_naming_the_key(setup):
    env, model, a, _ = setup
    other = {**IDENTITY, "env_steps": 2000}
    entries = [
        ModelEntry("AxEnt", 0, model, a, IDENTITY),
        ModelEntry("IndNoise", 3, model, a, other),
    ]
    with pytest.raises(
        ValueError,
        match=r"'env_steps' differs: AxEnt seed 0 has 1000, "
        r"IndNoise seed 3 has 2000",
    ):
        evaluate(entries, CONFIG, env)
    no_learner = {"env_steps": 1000}
    with pytest.raises(ValueError, match=r"'learner' differs: .* CorNoise seed 0 has '<missing>'"):
        evaluate([entries[0], ModelEntry("CorNoise", 0, model, a, no_learner)], CONFIG, env)
    with pytest.raises(ValueError, match="AxEnt seed 0 appears twice"):
        evaluate([entries[0], entries[0]], CONFIG, env)


def test_same_params_give_identical_rewards_on_the_same_targets(evaluated):
    result, _ = evaluated
    ax, ind, cor = (_per_seed(result, s) for s in ("AxEnt", "IndNoise", "CorNoise"))
    np.testing.assert_array_equal(ax[0], ind[0])
    np.testing.assert_array_equal(ax[1], ind[1])
    np.testing.assert_array_equal(ax[1], cor[0])
    assert np.all(np.isfinite(ax[0])) and ax[0].max() > 0  # not vacuous: the hand touched
    assert not np.array_equal(ax[0], ax[1])  # and the params matter


def test_rewards_and_scripted_reference_follow_mpc_run(setup, evaluated):
    env, model, a, _ = setup
    result, _ = evaluated
    targets, traj = plan_episodes(model, a, env, "max_fingertip", CONFIG)  # cached program
    finite = episode_stats(traj).kept
    ref, _ = mpc_run.scripted_reference(env, np.asarray(traj.rewards), finite, CONFIG.seed)
    np.testing.assert_allclose(_per_seed(result, "AxEnt")[0], ref["mpc_reward_per_episode_to_T-1"])
    scripted = np.asarray(result["scripted"]["reward_per_episode"], float)
    np.testing.assert_allclose(scripted, ref["scripted_reward_per_episode"])
    assert scripted.min() > 0  # the scripted grasp reaches the fingertips within T steps
    np.testing.assert_allclose(result["targets"]["size"], targets.size)
    assert result["config"]["seed"] == 1_000_003 and result["identity"] == IDENTITY


def test_prob_better_and_finding_of_identical_strategies(evaluated):
    result, logs = evaluated
    p = result["prob_axent_better"]
    assert (p["IndNoise"]["p"], p["IndNoise"]["lo"], p["IndNoise"]["hi"]) == (0.5, 0.5, 0.5)
    assert p["scripted"]["num_pairs"] == 2 * CONFIG.num_episodes and 0 <= p["scripted"]["p"] <= 1
    ax, ind = result["strategies"]["AxEnt"], result["strategies"]["IndNoise"]
    assert ax["ci_seeds"] == ind["ci_seeds"] and ax["mean"] == ind["mean"]
    assert ax["ci_seeds"][0] <= ax["mean"] <= ax["ci_seeds"][1]
    assert result["finding"]["code"] == "inconclusive"
    assert "inconclusive" in logs[-1]


def test_report_files_and_table(evaluated, tmp_path):
    from PIL import Image

    result, _ = evaluated
    md, html = write_report(str(tmp_path), result)
    for f in ("comparison.json", "rewards_boxplot.png", "report.md", "report.html"):
        assert os.path.isfile(tmp_path / f), f
    assert Image.open(tmp_path / "rewards_boxplot.png").size[0] > 100
    assert json.load(open(tmp_path / "comparison.json")) == json.loads(json.dumps(result))
    page = open(html).read()
    assert 'id="comparison"' in page and "P(AxEnt better)" in page
    assert page.count("<tr>") >= 5 + 1 and "data:image/png;base64," in page
    text = open(md).read()
    assert "| IndNoise | 2 | 6 (0 dropped) |" in text and "0.500 [0.500, 0.500]" in text
    assert "scripted grasp (reference)" in text and result["finding"]["sentence"] in text
    assert result["power"] is not None and "## Power: how many seeds this comparison needs" in text
    # the fixture's strategies hold the same models: no difference, no seed count resolves it
    assert "| IndNoise | 0.0 | > 10000 |" in text


# ------------------------------------------------------------------ behaviours, MJX


def test_behaviours_measures_three_objectives_and_writes_its_files(behaved, evaluated):
    result, out, logs = behaved
    assert list(result["objectives"]) == list(OBJECTIVES)
    for name, o in result["objectives"].items():
        c = np.asarray(o["contact_rate"]["per_episode"], float)
        assert c.shape == (CONFIG.num_episodes,) and np.all((c >= 0) & (c <= 1)), name
        assert o["contact_rate"]["mean"] == pytest.approx(c.mean())
        for f in o["figures"]:
            assert os.path.getsize(os.path.join(out, f)) > 0, f
    for f in ("behaviours.json", "behaviour_rates.png"):
        assert os.path.isfile(os.path.join(out, f))
    if result["gif_skipped"]:
        assert any("skipping the GIFs" in line for line in logs)
    else:
        assert all(len(o["figures"]) == 2 for o in result["objectives"].values())
    # The same model, program and targets as evaluate's AxEnt seed 0.
    tip = np.asarray(result["objectives"]["max_fingertip"]["reward"]["per_episode"], float)
    np.testing.assert_array_equal(tip, _per_seed(evaluated[0], "AxEnt")[0])
    assert result["verdict"]["code"] in ("agrees", "disagrees", "inconclusive")
    assert json.load(open(os.path.join(out, "behaviours.json")))["verdict"] == result["verdict"]


def test_behaviours_section_renders(behaved):
    from preco_jax import report_doc as doc

    result, out, _ = behaved
    _, html = doc.write(doc.Document("b", (), (behaviours_section(result),)), out)
    page = unescape(open(html).read())
    assert 'id="behaviours"' in page and "min_entropy" in page
    assert page.count("data:image/png;base64,") == 1 + len(OBJECTIVES)
    assert result["verdict"]["sentence"].split(":")[0] in page
