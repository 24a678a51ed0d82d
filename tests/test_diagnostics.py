"""Diagnostic and baseline probes: frozen parameters stay bitwise frozen; training learns;
S seeds train as one program, each seed bitwise as it would alone."""

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from preco_jax import budget
from preco_jax import data as data_lib
from preco_jax.config import get_preset
from preco_jax.diagnostics import probe_training
from preco_jax.diagnostics import probes as diagnostics
from preco_jax.model.preco import make_preco
from preco_jax.training import seeds as seeds_lib

N, T, D, A = 12, 8, 5, 2


def _dataset(seed=0, n=N):
    rng = np.random.default_rng(seed)
    cls = np.arange(n) % 3
    obs = rng.normal(size=(n, T, D)).astype(np.float32)
    obs[:, :3, 0] += 2.0 * cls[:, None]  # the class shows early in the episode only
    return data_lib.Dataset(
        observations=obs,
        actions=rng.normal(size=(n, T, A)).astype(np.float32),
        contact=np.zeros((n, T), bool),
        labels={
            "shape_class": cls.astype(np.int32),
            "size": rng.uniform(0.02, 0.05, (n, 3)).astype(np.float32),
            "yaw": rng.uniform(-1.5, 1.5, n).astype(np.float32),
        },
        sensor_names=tuple(f"s{i}" for i in range(D)),
    )


def _bits(tree):
    return [np.asarray(x).tobytes() for x in jax.tree.leaves(tree)]


CFG = diagnostics.ProbeConfig(hidden_size=8, batch_size=4, learning_rate=1e-2)


def _init(kind, preco=None, preco_params=None, key=1):
    """Probe ``kind`` and its unstacked initial params."""
    probe = diagnostics.make_probe(kind, CFG, preco)
    if kind == "diagnostic":
        fm, fs = diagnostics.state_statistics(preco, preco_params, _dataset())
        assert fm.shape == fs.shape == (preco.config.state_size,) and np.all(fs > 0)
        return probe, probe.init(
            jax.random.PRNGKey(key), preco_params=preco_params, feat_mean=fm, feat_std=fs
        )
    return probe, probe.init(jax.random.PRNGKey(key), obs_mean=np.zeros(D), obs_std=np.ones(D))


def _stacked(kind, num_seeds):
    """Probe ``kind`` and initial params of ``num_seeds`` seeds (init keys 10, 11, ...)."""
    inits = [_init(kind, key=10 + i)[1] for i in range(num_seeds)]
    return diagnostics.make_probe(kind, CFG), seeds_lib.stack(inits)


def _quiet(_):
    pass


def test_diagnostic_leaves_dynamics_params_bitwise_unchanged_and_learns_head(tmp_path):
    preco = make_preco(get_preset("tiny"))
    preco_params = preco.init(jax.random.PRNGKey(0))
    before = _bits(preco_params)
    probe, params = _init("diagnostic", preco, preco_params)
    head_before = _bits(params["trainable"])
    stacked, losses = probe_training.train_probe(
        probe,
        seeds_lib.stack([params]),
        _dataset(),
        6,
        seeds=[0],
        checkpoint_dir=str(tmp_path / "d"),
        chunk_steps=3,
        log=_quiet,
    )
    assert np.shape(losses) == (2, 1)  # chunks x seeds
    trained = seeds_lib.unstack(stacked, 0)
    assert _bits(trained["frozen"]["preco"]) == before
    assert _bits(preco_params) == before
    assert _bits(trained["trainable"]) != head_before
    # And no gradient reaches the dynamics params at all.
    ds = _dataset()
    y = {k: jnp.asarray(v[0]) for k, v in diagnostics.episode_targets(ds).items()}
    g = jax.grad(lambda p: probe.loss(p, ds.observations[0], ds.actions[0], y)[0].sum())(trained)
    assert all(np.all(np.asarray(x) == 0) for x in jax.tree.leaves(g["frozen"]))
    assert any(np.any(np.asarray(x) != 0) for x in jax.tree.leaves(g["trainable"]))


def test_randlstm_keeps_lstm_weights_and_lstm_trains_them():
    ds = _dataset()
    probe, params = _init("randlstm")
    assert "lstm" in params["frozen"] and "lstm" not in params["trainable"]
    lstm_before = _bits(params["frozen"]["lstm"])
    trained, _ = probe_training.train_probe(
        probe, seeds_lib.stack([params]), ds, 5, [0], log=_quiet
    )
    trained = seeds_lib.unstack(trained, 0)
    assert _bits(trained["frozen"]["lstm"]) == lstm_before
    assert _bits(trained["trainable"]["head"]) != _bits(params["trainable"]["head"])
    probe2, params2 = _init("lstm")
    trained2, _ = probe_training.train_probe(
        probe2, seeds_lib.stack([params2]), ds, 5, [0], log=_quiet
    )
    trained2 = seeds_lib.unstack(trained2, 0)
    assert _bits(trained2["trainable"]["lstm"]) != _bits(params2["trainable"]["lstm"])


def test_resume_matches_uninterrupted(tmp_path):
    """Two seeds on their own datasets of unequal length, killed after a chunk."""
    data = [_dataset(0, n=12), _dataset(1, n=7)]
    probe, params = _stacked("mlp", 2)
    straight, _ = probe_training.train_probe(
        probe, params, data, 6, [3, 4], chunk_steps=3, log=_quiet
    )
    path = str(tmp_path / "m")
    with pytest.raises(budget.BudgetExceeded):  # stops after its first saved chunk
        probe_training.train_probe(
            probe,
            params,
            data,
            6,
            [3, 4],
            checkpoint_dir=path,
            chunk_steps=3,
            log=_quiet,
            deadline=budget.Deadline(0.0),
        )
    assert probe_training.saved_step(path) == 3
    assert probe_training.saved_seeds(path) == [3, 4]
    logs = []
    resumed, losses = probe_training.train_probe(
        probe, params, data, 6, [3, 4], checkpoint_dir=path, chunk_steps=3, log=logs.append
    )
    assert any("resuming at step 3/6" in m for m in logs)
    assert any(re.search(r"step 6/6 loss \d+\.\d{4}/\d+\.\d{4}", m) for m in logs), logs
    assert np.shape(losses) == (2, 2) and np.all(np.isfinite(losses))
    assert _bits(resumed) == _bits(straight)
    assert _bits(probe_training.load_params(probe, path, params)) == _bits(straight)


def test_a_corrupt_probe_checkpoint_falls_back_to_the_previous_one(tmp_path):
    data = [_dataset(0, n=12), _dataset(1, n=7)]  # as in the resume test: its compiled chunk
    probe, params = _stacked("mlp", 2)
    path = tmp_path / "m"
    probe_training.train_probe(
        probe, params, data, 6, [3, 4], checkpoint_dir=str(path), chunk_steps=3, log=_quiet
    )
    at_3, _ = probe_training.train_probe(probe, params, data, 3, [3, 4], chunk_steps=3, log=_quiet)
    for f in (path / "6").rglob("*"):  # damage every data file of the newest checkpoint
        if f.is_file() and f.stat().st_size > 64 and "meta" not in f.parts:
            f.write_bytes(b"\0" * f.stat().st_size)
    loaded = probe_training.load_params(probe, str(path), params)
    assert _bits(loaded) == _bits(at_3)


def test_lstm_remembers_what_mlp_cannot():
    """The class is visible in x only for t < 3: after training, the LSTM keeps it later
    on held-out episodes, the memoryless MLP cannot."""
    ds, test = _dataset(0, n=48), _dataset(1, n=30)
    cfg = diagnostics.ProbeConfig(hidden_size=16, batch_size=16, learning_rate=1e-2)
    accs = {}
    for kind in ("mlp", "lstm"):
        probe = diagnostics.make_probe(kind, cfg)
        params = probe.init(jax.random.PRNGKey(0), obs_mean=np.zeros(D), obs_std=np.ones(D))
        trained, _ = probe_training.train_probe(
            probe, seeds_lib.stack([params]), ds, 300, [0], chunk_steps=300, log=_quiet
        )
        out = diagnostics.make_eval_fn(probe)(seeds_lib.unstack(trained, 0), test)
        assert out["ce"].shape == (30, T)
        accs[kind] = out["correct"][:, -1].mean()
    assert accs["lstm"] >= 0.75, accs  # chance is 1/3
    assert accs["mlp"] < 0.6, accs


def test_bad_kind_and_missing_preco():
    with pytest.raises(ValueError, match="unknown probe"):
        diagnostics.make_probe("gru", CFG)
    with pytest.raises(ValueError, match="needs a PreCo"):
        diagnostics.make_probe("diagnostic", CFG)


@pytest.mark.parametrize(
    "kind, per_seed", [("lstm", False), ("mlp", True)], ids=["shared_data", "per_seed_data"]
)
def test_a_seed_trained_beside_others_is_bitwise_the_seed_trained_alone(kind, per_seed):
    """Seed 1 alone (S=1) and between seeds 0 and 2 (S=3): the same bits, with one shared
    dataset and with per-seed datasets of 12, 7 and 3 episodes (3 < batch size 4)."""
    data = [_dataset(0, n=12), _dataset(1, n=7), _dataset(2, n=3)] if per_seed else _dataset()
    probe, params = _stacked(kind, 3)
    together, losses3 = probe_training.train_probe(
        probe, params, data, 4, [0, 1, 2], chunk_steps=2, log=_quiet
    )
    alone, losses1 = probe_training.train_probe(
        probe,
        seeds_lib.stack([seeds_lib.unstack(params, 1)]),
        [data[1]] if per_seed else data,
        4,
        [1],
        chunk_steps=2,
        log=_quiet,
    )
    paths = [jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_flatten_with_path(alone)[0]]
    pairs = zip(paths, _bits(seeds_lib.unstack(together, 1)), _bits(alone), strict=True)
    differ = [p for p, a, b in pairs if a != b]
    assert not differ, f"seed 1 differs beside others in {differ}"
    assert [row[1] for row in losses3] == [row[0] for row in losses1]
    # The seeds beside it did train, on their own keys and data.
    assert _bits(seeds_lib.unstack(together, 0)) != _bits(seeds_lib.unstack(together, 2))


def test_resuming_with_other_seeds_is_refused_and_keeps_the_checkpoint(tmp_path):
    ds = _dataset()
    probe, params = _stacked("mlp", 3)
    path = str(tmp_path / "m")
    probe_training.train_probe(probe, params, ds, 3, [0, 1, 2], checkpoint_dir=path, log=_quiet)
    with pytest.raises(ValueError, match=r"seeds \[0, 1, 2\].*seeds \[2, 1, 0\]"):
        probe_training.train_probe(probe, params, ds, 6, [2, 1, 0], checkpoint_dir=path, log=_quiet)
    _, two = _stacked("mlp", 2)
    with pytest.raises(ValueError, match=r"seeds \[0, 1, 2\] \(S=3\).*seeds \[0, 1\] \(S=2\)"):
        probe_training.train_probe(probe, two, ds, 6, [0, 1], checkpoint_dir=path, log=_quiet)
    with pytest.raises(ValueError, match="S=2"):
        probe_training.load_params(probe, path, two)
    with pytest.raises(ValueError, match="stacked for 3 seeds"):
        probe_training.train_probe(probe, params, ds, 6, [0, 1], log=_quiet)
    with pytest.raises(TypeError, match="sequence of ints"):
        probe_training.train_probe(probe, params, ds, 6, 0, log=_quiet)
    with pytest.raises(ValueError, match="2 datasets for 3 seeds"):
        probe_training.train_probe(probe, params, [ds, ds], 6, [0, 1, 2], log=_quiet)
    # Refused before anything was read: the checkpoint is neither altered nor quarantined.
    assert probe_training.saved_step(path) == 3 and probe_training.saved_seeds(path) == [0, 1, 2]
    assert not (tmp_path / "m_corrupt").exists()


def test_a_non_finite_loss_names_kind_seed_and_step_and_keeps_the_last_checkpoint(tmp_path):
    probe, params = _stacked("mlp", 2)
    path = str(tmp_path / "m")
    good = [_dataset(0), _dataset(1)]
    probe_training.train_probe(probe, params, good, 3, [5, 6], checkpoint_dir=path, log=_quiet)
    bad = _dataset(1)
    bad.observations[:] = np.nan
    with pytest.raises(FloatingPointError, match=r"\[mlp\] non-finite loss for seed 6 at step 4"):
        probe_training.train_probe(
            probe, params, [good[0], bad], 6, [5, 6], checkpoint_dir=path, log=_quiet
        )
    assert probe_training.saved_step(path) == 3


def test_the_diagnostic_reads_the_chosen_part_of_the_preco_state():
    preco = make_preco(get_preset("tiny"))
    params = preco.init(jax.random.PRNGKey(0))
    ds = _dataset()
    xs, us = jnp.asarray(ds.observations[0]), jnp.asarray(ds.actions[0])
    h_c, h_p = preco.filter(params, xs, us)
    hid = preco.config.preco_hidden_size
    assert np.all(np.abs(h_c[:, hid:]) < 1)  # [c, o]: the output o = gate * tanh(c) is in (-1, 1)
    want = {
        "corrected": h_c,
        "predicted": h_p,
        "corrected_cell": h_c[:, :hid],
        "corrected_output": h_c[:, hid:],
        "predicted_cell": h_p[:, :hid],
        "predicted_output": h_p[:, hid:],
    }
    assert set(want) == set(diagnostics.PROBED_STATES)
    for state, h in want.items():
        cfg = diagnostics.ProbeConfig(hidden_size=8, batch_size=4, state=state)
        probe = diagnostics.make_probe("diagnostic", cfg, preco)
        fm, fs = diagnostics.state_statistics(preco, params, ds, state=state)
        assert fm.shape == fs.shape == (h.shape[-1],), state
        p = probe.init(jax.random.PRNGKey(1), preco_params=params, feat_mean=fm, feat_std=fs)
        features = diagnostics.probe_features("diagnostic", preco, diagnostics.Lstm(8, 1), state)
        f = features(p["frozen"], p["trainable"], xs, us)
        np.testing.assert_allclose(f * fs + fm, h, atol=1e-5, err_msg=state)
        assert probe.apply(p, xs, us)["logits"].shape == (T, 3)
    with pytest.raises(ValueError, match="probe state 'cell' is not one of"):
        diagnostics.ProbeConfig(state="cell")


def test_only_the_shape_trains_a_probe_s_features_size_and_yaw_are_readouts():
    """The LSTM trunk, the head's hidden layer and the logits get the same gradient whatever
    the size and yaw targets (the paper's diagnostic classifies the shape); the size and
    yaw readouts do learn from theirs."""
    ds = _dataset()
    probe, params = _init("lstm")
    y = diagnostics.episode_targets(ds)
    other = {**y, "size": y["size"][::-1] * 3.0, "yaw": -y["yaw"]}

    def grads(targets):
        def loss(trainable):
            total, _ = jax.vmap(probe.loss, in_axes=(None, 0, 0, 0))(
                {**params, "trainable": trainable},
                jnp.asarray(ds.observations),
                jnp.asarray(ds.actions),
                jax.tree.map(jnp.asarray, targets),
            )
            return total.mean()

        return jax.grad(loss)(params["trainable"])

    g, g_other = grads(y), grads(other)
    head, head_other = g.pop("head"), g_other.pop("head")
    assert _bits(g) == _bits(g_other)  # the LSTM
    for name in ("Dense_0", "Dense_1"):  # hidden layer and shape logits
        assert _bits(head[name]) == _bits(head_other[name])
    for name in ("Dense_2", "Dense_3"):  # size and yaw readouts
        assert _bits(head[name]) != _bits(head_other[name])


def test_group_statistics_are_each_group_s_own_and_an_empty_group_takes_all_steps():
    rng = np.random.default_rng(0)
    values = rng.normal(size=(7, 5, 3)) * [1.0, 1e-3, 0.0] + [0.0, 5.0, 2.0]
    groups = rng.integers(0, 3, (7, 5))  # group 3 of 4 has no step
    mean, std = diagnostics.group_statistics(values, groups, 4, chunk=2)
    for g in range(3):
        rows = values[groups == g]
        np.testing.assert_allclose(mean[g], rows.mean(0), rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(std[g, :2], rows.std(0)[:2], rtol=1e-4)
    np.testing.assert_allclose(mean[3], values.reshape(-1, 3).mean(0), rtol=1e-5, atol=1e-6)
    assert np.all(std[:, 2] == 1.0)  # a constant feature is not blown up


def _phased(seed, n=N):
    """``_dataset`` with phase labels: closed at steps 2-3, release at 4, rest from 5."""
    import dataclasses

    ds = _dataset(seed, n)
    phase = np.tile(np.array([0, 1, 2, 2, 3, 0, 0, 0], np.int32), (n, 1))
    return dataclasses.replace(ds, labels={**ds.labels, "phase": phase})


def test_validation_keeps_each_window_s_best_checkpoint_and_a_resume_reproduces_it(tmp_path):
    probe, params = _stacked("mlp", 2)
    fit, val = [_phased(1), _phased(2)], [_phased(3, 6), _phased(4, 6)]
    validation = probe_training.Validation(val, every=3)  # scored at 3, 6, 8; saved at 4, 8
    straight = probe_training.train_probe_selected(
        probe, params, fit, validation, 8, [3, 4], chunk_steps=4, log=_quiet
    )
    evaluate = diagnostics.make_eval_fn(probe)
    for j, name in enumerate(straight.selections):
        for i in range(2):
            ce = evaluate(seeds_lib.unstack(straight.params[name], i), val[i])["ce"]
            mask = probe_training.selection_masks(val[i].labels["phase"], ce.shape)[name]
            score = probe_training.masked_episode_mean(ce, mask).mean()
            # the kept params are the ones that scored the kept value, and it is the best seen
            np.testing.assert_allclose(score, straight.val_ce[i, j], rtol=1e-5)
            assert straight.step[i, j] in (3, 6, 8)
    path = str(tmp_path / "sel")
    with pytest.raises(budget.BudgetExceeded):
        probe_training.train_probe_selected(
            probe,
            params,
            fit,
            validation,
            8,
            [3, 4],
            checkpoint_dir=path,
            chunk_steps=4,
            log=_quiet,
            deadline=budget.Deadline(0.0),
        )
    resumed = probe_training.train_probe_selected(
        probe, params, fit, validation, 8, [3, 4], checkpoint_dir=path, chunk_steps=4, log=_quiet
    )
    assert _bits(resumed.params) == _bits(straight.params)
    np.testing.assert_array_equal(resumed.step, straight.step)
    loaded = probe_training.load_selected(probe, path, params)
    assert _bits(loaded.params) == _bits(straight.params)
    with pytest.raises(ValueError, match="with validation selection"):
        probe_training.train_probe(probe, params, fit, 8, [3, 4], checkpoint_dir=path, log=_quiet)


def test_per_group_standardisation_puts_a_faint_resting_trace_at_unit_scale():
    import dataclasses

    ds = _phased(0)
    obs = np.array(ds.observations)
    obs[:, 5:, 1] = 1e-3 * rng_normal((N, 3))  # the rest steps of sensor 1 barely move
    ds = dataclasses.replace(ds, observations=obs)
    groups = diagnostics.step_groups_of(ds)
    mean, std = diagnostics.group_statistics(ds.observations, groups, len(diagnostics.GROUPS))
    probe = diagnostics.make_probe("mlp", CFG)
    p = probe.init(jax.random.PRNGKey(0), obs_mean=mean, obs_std=std)
    features = diagnostics.probe_features("mlp", None, diagnostics.Lstm(8, 1))
    z = jax.vmap(lambda x, u, g: features(p["frozen"], p["trainable"], x, u, g))(
        jnp.asarray(ds.observations), jnp.asarray(ds.actions), jnp.asarray(groups)
    )
    np.testing.assert_allclose(np.asarray(z)[:, 5:, 1].std(), 1.0, rtol=1e-3)
    with pytest.raises(ValueError, match="group"):
        probe.apply(p, jnp.asarray(obs[0]), jnp.asarray(ds.actions[0]))


def rng_normal(shape, seed=5):
    return np.random.default_rng(seed).normal(size=shape)


def test_read_state_is_the_diagnostic_at_that_step_and_planning_makes_it_surer():
    import dataclasses

    """``read_state`` on one filtered state gives the logits ``apply`` gives at that step,
    under global and per-group statistics; the shape-entropy cost built on it is the
    Shannon entropy of those logits, and planning through the PreCo's predictor lowers it."""
    from preco_jax.control import identify
    from preco_jax.control.planner import PlannerConfig, make_planner

    preco = make_preco(get_preset("tiny"))
    params = preco.init(jax.random.PRNGKey(0))
    ds = _phased(3)
    xs, us = jnp.asarray(ds.observations[1]), jnp.asarray(ds.actions[1])
    group = jnp.asarray(diagnostics.step_groups_of(ds)[1])
    h_c, h_p = preco.filter(params, xs, us)
    # The last case standardises per window: the refusals below are about it.
    cases = (("predicted", h_p, False), ("corrected_output", h_c, False), ("corrected", h_c, True))
    for state, h, per_group in cases:
        cfg = diagnostics.ProbeConfig(hidden_size=8, batch_size=4, state=state)
        probe = diagnostics.make_probe("diagnostic", cfg, preco)
        fm, fs = diagnostics.state_statistics(preco, params, ds, state=state, per_group=per_group)
        p = probe.init(jax.random.PRNGKey(2), preco_params=params, feat_mean=fm, feat_std=fs)
        want = probe.apply(p, xs, us, group)["logits"]
        got = jax.vmap(lambda h, g, p=p, cfg=cfg: diagnostics.read_state(p, cfg, h, g))(h, group)
        np.testing.assert_allclose(got["logits"], want, rtol=1e-5, atol=1e-5, err_msg=state)
    with pytest.raises(ValueError, match="standardises per window"):
        identify.shape_logits(probe, p)
    with pytest.raises(ValueError, match="needs the diagnostic"):
        identify.shape_logits(diagnostics.make_probe("mlp", cfg), p)

    cfg = diagnostics.ProbeConfig(hidden_size=8, batch_size=4, state="predicted")
    probe = diagnostics.make_probe("diagnostic", cfg, preco)
    fm, fs = diagnostics.state_statistics(preco, params, ds, state="predicted")
    p = probe.init(jax.random.PRNGKey(2), preco_params=params, feat_mean=fm, feat_std=fs)
    cost = identify.shape_entropy_cost(probe, p)
    prob = jax.nn.softmax(diagnostics.read_state(p, cfg, h_p[4])["logits"])
    entropy = -float(jnp.sum(prob * jnp.log(prob)))
    np.testing.assert_allclose(cost(params, h_p[4], us[0]), entropy, rtol=1e-5)
    config = PlannerConfig(horizon=4, action_size=A, iterations=15, learning_rate=0.3)
    planner = make_planner(config, preco.predict, cost)
    # Away from u = 0, where an untrained PreCo's control gradient is exactly zero.
    _, result = jax.jit(planner.plan)(params, planner.init(jnp.full(A, 0.5)), h_c[3])
    obj = np.asarray(result.objective)
    assert 0.1 < obj[0] < 4 * np.log(3) and obj[-1] < obj[0] - 1e-3, obj
    plan = {"ce": np.array([[1.0, 0.2], [1.0, 0.5]]), "correct": np.array([[0, 1], [0, 0.0]])}
    ref = {"ce": np.array([[1.0, 0.6], [1.0, 0.7]]), "correct": np.array([[0, 1], [1, 1.0]])}
    (row,) = identify.compare(plan, ref, [1])["by_step"]
    assert row == {
        "step": 1,
        "plan_accuracy": 0.5,
        "reference_accuracy": 1.0,
        "plan_ce": pytest.approx(0.35),
        "reference_ce": pytest.approx(0.65),
        "plan_lower_ce": 1.0,
    }
    assert identify.compare(ref, plan, [1])["by_step"][0]["plan_lower_ce"] == 0.0
    # The state penalty adds the mean square of the standardised input, nothing else.
    z2 = float(jnp.mean(((h_p[4] - fm) / fs) ** 2))
    penalised = identify.shape_entropy_cost(probe, p, state_penalty=0.5)
    np.testing.assert_allclose(penalised(params, h_p[4], us[0]), entropy + 0.5 * z2, rtol=1e-5)

    # mpc_run's table: the targets both kept stable, paired by episode index whatever the
    # order, the diagnostic's accuracy on each; and the steps every identify_every and the last.
    from preco_jax.control import mpc_run

    ds4 = ds.select([0, 1, 2, 3])
    ds4 = dataclasses.replace(
        ds4, labels={**ds4.labels, "episode_index": np.arange(4, dtype=np.int64)}
    )
    mpc, ref = ds4.select([3, 0, 2]), ds4.select([1, 2, 3])  # 0 and 1 unstable on one side
    table = mpc_run.identification((probe, p), mpc, ref, 3, "d")
    assert table["num_episodes"] == 2 and [r["step"] for r in table["by_step"]] == [2, 5, 7]
    both = identify.identification(probe, p, ds4.select([2, 3]))
    for r in table["by_step"]:
        assert r["plan_ce"] == r["reference_ce"] == pytest.approx(both["ce"][:, r["step"]].mean())
    with pytest.raises(ValueError, match="no target kept stable"):
        mpc_run.identification((probe, p), ds4.select([0]), ds4.select([1]), 3, "d")
