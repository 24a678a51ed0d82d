"""Fig. 6: the shape diagnostic on an active and a passive model (``active.awareness``).

The statistics are checked on synthetic losses, where the answer is known; the pipeline on
small random-init ``active``-preset PreCos over scripted grasps on C MuJoCo (no MJX).
"""

import dataclasses
import json
import os

import jax
import numpy as np
import pytest

from preco_jax import report_doc as doc
from preco_jax.active.awareness import (
    AWARENESS_SIZES,
    WINDOWS,
    awareness_section,
    compare_awareness,
    compare_losses,
    verdict,
    verdict_over_models,
    window_masks,
)
from preco_jax.config import get_preset
from preco_jax.model.preco import make_preco

N, T = 40, 12
WIDTHS = ("control_embed", "sensor_embed", "preco", "mean", "stddev", "likelihood_mixture")
SMOKE = AWARENESS_SIZES["smoke"]


def _model(width: int, seed: int):
    overrides = {f"{k}_hidden_size": width for k in WIDTHS}
    preco = make_preco(
        get_preset("active", **overrides, control_embed_size=width, sensor_embed_size=width)
    )
    return preco, preco.init(jax.random.PRNGKey(seed))


def _episodes(rng):
    """Synthetic labels: every episode touches the target at steps 3..5 and is open after."""
    contact = np.zeros((N, T), bool)
    contact[:, 3:6] = True
    phase = np.zeros((N, T), np.int64)
    phase[:, 2:4], phase[:, 4:6], phase[:, 6:8] = 1, 2, 3  # closing, closed, opening, open
    return contact, phase, rng.gamma(2.0, 0.3, (N, T))


def test_window_masks():
    contact, phase, _ = _episodes(np.random.default_rng(0))
    contact[0] = False  # an episode that never touches has no step out of contact after it
    m = window_masks(contact, phase)
    assert set(m) == set(WINDOWS)
    np.testing.assert_array_equal(m["contact"], contact)
    assert not m["no_contact"][0].any()
    np.testing.assert_array_equal(np.flatnonzero(m["no_contact"][1]), np.arange(6, T))
    np.testing.assert_array_equal(np.flatnonzero(m["rest"][1]), np.arange(8, T))
    assert not (m["contact"] & m["no_contact"]).any()


def test_identical_losses_score_one_half_and_zero():
    contact, phase, ce = _episodes(np.random.default_rng(0))
    r = compare_losses(ce, ce.copy(), contact, phase, num_boot=100)
    pt = r["per_timestep"]
    for q in ("value", "lo", "hi"):
        assert pt["p_active_better"][q] == [0.5] * T
        assert pt["margin"][q] == [0.0] * T
    for w in WINDOWS:
        assert r["windows"][w]["p_active_better"]["value"] == 0.5
        assert r["windows"][w]["margin"]["value"] == 0.0
        assert r["windows"][w]["tie"] == 1.0
    v = verdict(r, num_classes=3)
    assert v["code"] == "inconclusive" and "inconclusive" in v["sentence"]
    assert (
        "P(active better) includes 0.5 and the 95% band of the margin includes 0" in v["sentence"]
    )


def test_planted_no_contact_advantage():
    contact, phase, passive = _episodes(np.random.default_rng(1))
    masks = window_masks(contact, phase)
    noise = np.random.default_rng(2).normal(0, 0.05, (N, T))
    active = passive + noise  # in contact: no difference beyond noise
    active[masks["no_contact"]] = 0.5 * passive[masks["no_contact"]]
    r = compare_losses(active, passive, contact, phase, num_boot=300)
    pt = r["per_timestep"]
    for t in range(6, T):  # out of contact after the touch
        assert pt["p_active_better"]["value"][t] > 0.9 and pt["p_active_better"]["lo"][t] > 0.5
        assert pt["margin"]["lo"][t] > 0
    for t in range(3, 6):
        assert pt["p_active_better"]["lo"][t] < 0.5 < pt["p_active_better"]["hi"][t]
    w = r["windows"]
    assert w["no_contact"]["p_active_better"]["lo"] > 0.5 and w["no_contact"]["margin"]["lo"] > 0
    assert w["contact"]["p_active_better"]["lo"] < 0.5 < w["contact"]["p_active_better"]["hi"]
    assert verdict(r, 3)["code"] == "supports"
    assert verdict(r, 1)["code"] == "untestable"
    mirrored = compare_losses(passive, active, contact, phase, num_boot=300)
    assert mirrored["windows"]["no_contact"]["p_active_better"]["hi"] < 0.5
    assert verdict(mirrored, 3)["code"] == "contradicts"


def _pair(code, p, margin):
    band = lambda v: {"value": v, "lo": v - 0.05, "hi": v + 0.05}  # noqa: E731
    return {
        "verdict": {"code": code},
        "windows": {"no_contact": {"p_active_better": band(p), "margin": band(margin)}},
    }


def test_the_verdict_over_models_needs_every_pair():
    agree = {s: _pair("supports", 0.8, 0.2) for s in range(3)}
    over = verdict_over_models(agree)
    assert over["code"] == "supports" and "3 pair(s)" in over["sentence"]
    assert "Margin over pairs: 0.200 +- 0.000" in over["sentence"]
    split = {0: _pair("supports", 0.8, 0.2), 1: _pair("contradicts", 0.2, -0.2)}
    assert verdict_over_models(split)["code"] == "inconclusive"
    weak = {0: _pair("supports", 0.8, 0.2), 1: _pair("inconclusive", 0.55, 0.01)}
    assert verdict_over_models(weak)["code"] == "inconclusive"
    against = {s: _pair("contradicts", 0.2, -0.1) for s in (4, 7)}
    assert verdict_over_models(against)["code"] == "contradicts"
    one = verdict_over_models({0: _pair("supports", 0.8, 0.2), 1: _pair("untestable", 0.5, 0)})
    assert one["code"] == "supports" and "One pair cannot speak" in one["sentence"]
    assert verdict_over_models({0: _pair("untestable", 0.5, 0.0)})["code"] == "untestable"


def test_shape_mismatch_is_refused():
    contact, phase, ce = _episodes(np.random.default_rng(0))
    with pytest.raises(AssertionError):
        compare_losses(ce, ce[:, :-1], contact, phase, num_boot=10)


@pytest.fixture(scope="module")
def env():
    import envs

    return envs.make("mpl_hand")


def _files(out: str) -> dict:
    assert os.path.getsize(os.path.join(out, "fig6.png")) > 1000
    assert not [f for f in os.listdir(out) if ".tmp" in f]
    with open(os.path.join(out, "awareness.json")) as f:
        return json.load(f)


def test_same_model_gives_identical_diagnostics(env, tmp_path):
    # Same model, seed and episodes: the two diagnostics train and score bitwise alike.
    model = _model(16, 0)
    r = compare_awareness(model, model, SMOKE, env, str(tmp_path), log=lambda s: None)
    saved = _files(str(tmp_path))
    assert saved["verdict"] == r["verdict"] and r["verdict"]["code"] == "inconclusive"
    pt = saved["per_timestep"]
    for key in ("p_active_better", "margin", "median_ce_active", "median_ce_passive"):
        assert len(pt[key]["value"]) == SMOKE.episode_length
    assert pt["p_active_better"]["value"] == [0.5] * SMOKE.episode_length
    assert pt["margin"]["value"] == [0.0] * SMOKE.episode_length
    assert pt["median_ce_active"] == pt["median_ce_passive"]
    assert saved["num_episodes"] + saved["num_dropped"]["test"] == SMOKE.test_episodes
    assert saved["windows"]["contact"]["num_steps"] > 0
    assert saved["windows"]["no_contact"]["num_steps"] > 0


def test_different_architectures(env, tmp_path):
    cfg = dataclasses.replace(SMOKE, probe_steps=6, probe_chunk=3)
    active, passive = _model(16, 1), _model(24, 2)
    logs = []
    r = compare_awareness(active, passive, cfg, env, str(tmp_path), log=logs.append)
    saved = _files(str(tmp_path))
    assert saved["models"]["active"]["state_size"] != saved["models"]["passive"]["state_size"]
    assert len(saved["models"]["active"]["train_loss_per_chunk"]) == 2
    p = np.asarray(saved["per_timestep"]["p_active_better"]["value"], float)
    assert p.shape == (cfg.episode_length,) and np.all((p >= 0) & (p <= 1))
    assert p.std() > 0  # two different models do not tie everywhere
    assert any(s.startswith("passive: [diagnostic]") for s in logs)
    assert r["verdict"]["sentence"] in logs

    md = doc.to_markdown(doc.Document("t", (), (awareness_section(saved),)))
    assert "Fig. 6" in md and "![" in md and "(fig6.png)" in md
    assert r["verdict"]["sentence"] in md
    assert md.count("| out of contact after the first touch |") == 1
    html = doc.to_html(doc.Document("t", (), (awareness_section(saved),)), str(tmp_path))
    assert "data:image/png;base64," in html
