"""The orientation diagnostic (diagnostics/orientation.py) and the turntable experiment
(shadow/stages.py, experiments/shadow.py): angles across the wrap, the statistics, the
probe's targets, and one smoke run end to end."""

import os

import numpy as np
import pytest

from preco_jax import data as data_lib
from preco_jax import io
from preco_jax.diagnostics import orientation as ori
from preco_jax.diagnostics import probe_training, probes
from preco_jax.shadow import stages

TWO_PI = 2 * np.pi


def test_angular_error_across_the_wrap():
    rng = np.random.default_rng(0)
    pred, theta = rng.uniform(-10, 10, 500), rng.uniform(0, TWO_PI, 500)
    brute = np.min([np.abs(pred - theta + TWO_PI * k) for k in range(-4, 5)], axis=0)
    np.testing.assert_allclose(ori.angular_error(pred, theta), brute, atol=1e-12)
    np.testing.assert_allclose(ori.angular_error(0.1, TWO_PI - 0.1), 0.2, atol=1e-12)
    np.testing.assert_allclose(ori.angular_error(-np.pi + 0.05, np.pi - 0.05), 0.1, atol=1e-12)
    assert ori.angular_error(np.pi, 0.0) == pytest.approx(np.pi)
    # through (sin, cos): a prediction of theta + 2 pi is exact, of theta + pi is the worst
    a = np.array([0.0, 0.01, TWO_PI - 0.01, 3.0])
    sc = np.stack([np.sin(a + TWO_PI), np.cos(a + TWO_PI)], -1)
    np.testing.assert_allclose(ori.angular_error(ori.predicted_angle(sc), a), 0, atol=1e-9)
    sc = np.stack([np.sin(a + np.pi), np.cos(a + np.pi)], -1)
    np.testing.assert_allclose(ori.angular_error(ori.predicted_angle(sc), a), np.pi, atol=1e-9)


def test_wrap_and_polar_rotation():
    np.testing.assert_allclose(
        ori.wrap(np.array([np.pi, -np.pi, 3 * np.pi, 0.5])), [np.pi, np.pi, np.pi, 0.5]
    )
    theta = np.array([0.05, TWO_PI - 0.05, 2.0, 4.0])
    off = np.array([-0.1, 0.1, 0.3, -0.7])  # prediction = truth + off, across the wrap for two
    pred = np.zeros((4, 3, 2))
    pred[:, 1] = np.stack([np.sin(theta + off), np.cos(theta + off)], -1)
    p = ori.polar_cones(pred, theta, step=1)
    np.testing.assert_allclose(p["relative"], off, atol=1e-6)
    assert p["cone50"] == pytest.approx(np.percentile(np.abs(off), 50))
    assert p["cone75"] == pytest.approx(np.percentile(np.abs(off), 75))


def test_summarize_p_fail():
    rng = np.random.default_rng(1)
    sensors = rng.uniform(0.5, 1.0, (30, 4))
    s = ori.summarize({"diagnostic": sensors * 0.5, "mlp": sensors}, num_boot=200)
    np.testing.assert_array_equal(s["p_fail"], 0.0)  # the model's errors halve every one
    s = ori.summarize({"diagnostic": sensors + 1.0, "mlp": sensors}, num_boot=200)
    np.testing.assert_array_equal(s["p_fail"], 1.0)
    same = rng.uniform(0, 1, (200, 3))
    s = ori.summarize({"diagnostic": same, "mlp": same[::-1]}, num_boot=400)
    assert all(0.1 < p < 0.9 for p in s["p_fail"])  # exchangeable: no verdict
    assert all(
        lo <= p <= hi for p, lo, hi in zip(s["p_fail"], s["p_fail_lo"], s["p_fail_hi"], strict=True)
    )
    k = s["kinds"]["mlp"]
    np.testing.assert_allclose(k["median"], np.rad2deg(np.median(same[::-1], 0)))
    assert np.all(np.array(k["lo"]) <= k["median"]) and np.all(np.array(k["hi"]) >= k["median"])
    with pytest.raises(ValueError, match="differ in shape"):
        ori.summarize({"diagnostic": same, "mlp": same[:, :2]}, num_boot=50)


def _angle_dataset(n: int, t: int, seed: int) -> data_lib.Dataset:
    """Episodes whose sensors read (sin, cos) of the angle plus noise."""
    rng = np.random.default_rng(seed)
    angle = rng.uniform(0, TWO_PI, n).astype(np.float32)
    x = np.stack([np.sin(angle), np.cos(angle)], -1)[:, None] + 0.05 * rng.normal(size=(n, t, 2))
    return data_lib.Dataset(
        observations=x.astype(np.float32),
        actions=np.zeros((n, t, 1), np.float32),
        contact=np.zeros((n, t), bool),
        labels={"shape_class": np.zeros(n, np.int32), "angle": angle},
        sensor_names=("a", "b"),
    )


def test_mlp_probe_learns_the_angle_with_its_length_chosen_on_validation():
    """Through ``train_probe_selected`` with the angle's targets, scored by its squared
    error: the kept params are the ones whose validation error was recorded (recomputed
    here), no worse there than the final params, and far below a guess on test episodes."""
    import jax

    from preco_jax.training import seeds as seeds_lib

    train, val, test = (_angle_dataset(n, 5, s) for n, s in ((64, 0), (16, 2), (32, 1)))
    cfg = probes.ProbeConfig(hidden_size=16, batch_size=16, learning_rate=1e-2)
    probe = ori.make_orientation_probe("mlp", cfg)
    init = probe.init(jax.random.PRNGKey(0), obs_mean=np.zeros(2), obs_std=np.ones(2))
    stacked = jax.tree.map(lambda a: np.asarray(a)[None], init)

    def selected(score, steps):
        return probe_training.train_probe_selected(
            probe,
            stacked,
            train,
            probe_training.Validation(val, 50, score),
            steps,
            [0],
            chunk_steps=steps,
            log=lambda m: None,
            targets=ori.angle_targets,
        )

    sel = selected("se", 300)
    j = sel.selections.index("all")
    chosen = seeds_lib.unstack(sel.params["all"], 0)
    evaluate = probes.make_eval_fn(probe, targets=ori.angle_targets)
    val_se = evaluate(chosen, val)["se"].mean()
    assert sel.step[0, j] in range(50, 301, 50)
    np.testing.assert_allclose(val_se, sel.val_ce[0, j], rtol=1e-5)
    # The same training without validation ends at step 300, one of the candidates.
    final, _ = probe_training.train_probe(
        probe,
        stacked,
        train,
        300,
        [0],
        chunk_steps=300,
        log=lambda m: None,
        targets=ori.angle_targets,
    )
    assert val_se <= evaluate(seeds_lib.unstack(final, 0), val)["se"].mean() * (1 + 1e-5)
    pred = ori.predict(probe, chosen, test)
    err = ori.angular_error(ori.predicted_angle(pred), test.labels["angle"][:, None])
    assert np.median(np.rad2deg(err)) < 15, np.median(np.rad2deg(err))
    with pytest.raises(ValueError, match="validation score 'ce' is not one of the mlp"):
        selected("ce", 50)


def test_model_view_drops_the_commands():
    from envs import shadow_turntable as st

    names = st.sensor_names()
    ds = data_lib.Dataset(
        observations=np.arange(2 * 3 * 69, dtype=np.float32).reshape(2, 3, 69),
        actions=np.zeros((2, 3, 20), np.float32),
        contact=np.zeros((2, 3), bool),
        labels={"shape_class": np.zeros(2, np.int32)},
        sensor_names=names,
    )
    v = stages.model_view(ds)
    assert v.observations.shape == (2, 3, 49) and v.sensor_names == names[20:]
    np.testing.assert_array_equal(v.observations, ds.observations[..., 20:])
    assert v.actions is ds.actions


def test_the_paper_size_collects_with_the_turntable_slipping(monkeypatch, tmp_path):
    import dataclasses
    import json

    import envs
    from preco_jax import budget
    from preco_jax.shadow import sizes

    class Stop(Exception):
        pass

    seen = {}

    def make(name, **kw):
        seen.update(kw, name=name)
        raise Stop

    monkeypatch.setattr(envs, "make", make)
    for name, slip in (("paper", True), ("small", False), ("smoke", False)):
        with pytest.raises(Stop):
            stages.collect_data(sizes.get_size(name), str(tmp_path), print, budget.NO_DEADLINE)
        assert seen == {"name": "shadow_turntable", "slip": slip}
    # A paper workdir of before the field was collected without slip: another run now.
    # A workdir of before the field was collected without slip: a `small` one resumes, a
    # `paper` one is another run now.
    for name in ("small", "paper"):
        spec = json.loads(json.dumps(dataclasses.asdict(sizes.get_size(name))))
        del spec["slip"]
        wd = tmp_path / name
        io.write_json(
            wd / "experiment.json", {"experiment": "shadow", "size": name, "seeds": [0], **spec}
        )
    stages.claim_workdir("small", str(tmp_path / "small"), [0], {})
    assert io.read_json(tmp_path / "small" / "experiment.json")["slip"] is False
    with pytest.raises(ValueError, match=r"different run \(slip: absent there, True now\)"):
        stages.claim_workdir("paper", str(tmp_path / "paper"), [0], {})


def test_smoke_end_to_end(tmp_path):
    workdir = str(tmp_path / "run")
    metrics = stages.run("smoke", workdir, [0], log=lambda m: None)
    o = metrics["per_seed"]["0"]
    assert o["polar_step"]["step"] == 40 and o["last_step"]["step"] == 80
    for at in (o["polar_step"], o["last_step"]):
        assert 0.0 <= at["p_fail"] <= 1.0
        for v in at["errors_deg"].values():
            assert 0.0 <= v["lo"] <= v["median"] <= v["hi"] <= 180.0
    summary = io.read_json(os.path.join(workdir, "seed_0", "eval", "summary.json"))
    assert set(summary["kinds"]) == set(ori.KINDS) and len(summary["p_fail"]) == 81
    assert len(summary["polar"]["diagnostic"]["relative"]) == 3  # one per test episode
    with np.load(os.path.join(workdir, "seed_0", "eval", "diagnostic.npz")) as z:
        err, pred = z["error"], z["prediction"]
    test = data_lib.load(os.path.join(workdir, "data", "test.npz"))
    np.testing.assert_allclose(
        err, ori.angular_error(ori.predicted_angle(pred), test.labels["angle"][:, None])
    )
    np.testing.assert_allclose(
        summary["kinds"]["diagnostic"]["median"], np.rad2deg(np.median(err, 0))
    )
    report = open(os.path.join(workdir, "report.md")).read()
    assert "Step 40 (hand open after the first grasp):" in report and "P(fail)" in report
    assert "The turntable holds its orientation (slip off)." in report
    sens = io.read_json(os.path.join(workdir, "seed_0", "eval", "sensitivity.json"))
    assert sens["step"] == 40 and o["sensitivity"] == sens
    for name in ("preco_state", "sensors"):
        m = sens[name]
        assert m["num_test"] == 3 and len(m["detected"]) == len(m["strengths"])
    assert "Linear readers at step 40 (positive control): PreCo states: median error" in report
    page = open(os.path.join(workdir, "report.html")).read()
    assert "data:image/png;base64," in page and "Step 40 (hand open after the first grasp):" in page
    assert os.path.getsize(os.path.join(workdir, "seed_0", "fig10.png")) > 10_000
    for name in stages.JOINT_STAGES:
        assert os.path.exists(os.path.join(workdir, "stages", f"{name}.json")), name
    assert set(metrics["probe_selected_step"]) == set(ori.KINDS)
    assert all(v[0] in (1, 2) for v in metrics["probe_selected_step"].values())
    assert "its training length is chosen on validation episodes (20%" in report
    again = stages.run("smoke", workdir, [0], log=lambda m: None)  # every stage skips
    assert again["per_seed"] == metrics["per_seed"]
    with pytest.raises(ValueError, match="different run .*'smoke' there, 'small' now"):
        stages.run("small", workdir, [0], log=lambda m: None)
    with pytest.raises(ValueError, match=r"different run \(seeds: \[0\] there, \[0, 1\] now\)"):
        stages.run("smoke", workdir, [0, 1], log=lambda m: None)
