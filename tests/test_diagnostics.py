"""Diagnostic and baseline probes: frozen parameters stay bitwise frozen; training learns."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from preco_jax import budget
from preco_jax import data as data_lib
from preco_jax.config import get_preset
from preco_jax.diagnostics import probes as diagnostics
from preco_jax.model.preco import make_preco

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


def _init(kind, preco=None, preco_params=None):
    probe = diagnostics.make_probe(kind, CFG, preco)
    if kind == "diagnostic":
        fm, fs = diagnostics.state_statistics(preco, preco_params, _dataset())
        assert fm.shape == fs.shape == (preco.config.state_size,) and np.all(fs > 0)
        return probe, probe.init(
            jax.random.PRNGKey(1), preco_params=preco_params, feat_mean=fm, feat_std=fs
        )
    return probe, probe.init(jax.random.PRNGKey(1), obs_mean=np.zeros(D), obs_std=np.ones(D))


def test_diagnostic_leaves_dynamics_params_bitwise_unchanged_and_learns_head(tmp_path):
    preco = make_preco(get_preset("tiny"))
    preco_params = preco.init(jax.random.PRNGKey(0))
    before = _bits(preco_params)
    probe, params = _init("diagnostic", preco, preco_params)
    head_before = _bits(params["trainable"])
    trained, losses = diagnostics.train_probe(
        probe, params, _dataset(), 6, seed=0, checkpoint_dir=str(tmp_path / "d"),
        chunk_steps=3, log=lambda s: None,
    )  # fmt: skip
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
    trained, _ = diagnostics.train_probe(probe, params, ds, 5, seed=0, log=lambda s: None)
    assert _bits(trained["frozen"]["lstm"]) == lstm_before
    assert _bits(trained["trainable"]["head"]) != _bits(params["trainable"]["head"])
    probe2, params2 = _init("lstm")
    trained2, _ = diagnostics.train_probe(probe2, params2, ds, 5, seed=0, log=lambda s: None)
    assert _bits(trained2["trainable"]["lstm"]) != _bits(params2["trainable"]["lstm"])


def test_resume_matches_uninterrupted(tmp_path):
    ds = _dataset()
    probe, params = _init("mlp")
    straight, _ = diagnostics.train_probe(
        probe, params, ds, 6, seed=3, chunk_steps=3, log=lambda s: None
    )
    path = str(tmp_path / "m")
    with pytest.raises(budget.BudgetExceeded):  # stops after its first saved chunk
        diagnostics.train_probe(probe, params, ds, 6, seed=3, checkpoint_dir=path,
                                chunk_steps=3, log=lambda s: None, deadline=budget.Deadline(0.0))  # fmt: skip
    assert diagnostics.saved_step(path) == 3
    logs = []
    resumed, losses = diagnostics.train_probe(
        probe, params, ds, 6, seed=3, checkpoint_dir=path, chunk_steps=3, log=logs.append
    )
    assert any("resuming at step 3/6" in m for m in logs)
    assert len(losses) == 2
    assert _bits(resumed) == _bits(straight)
    assert _bits(diagnostics.load_params(probe, path, params)) == _bits(straight)


def test_a_corrupt_probe_checkpoint_falls_back_to_the_previous_one(tmp_path):
    ds = _dataset()
    probe, params = _init("mlp")
    path = tmp_path / "m"
    diagnostics.train_probe(probe, params, ds, 6, seed=3, checkpoint_dir=str(path),
                            chunk_steps=3, log=lambda s: None)  # fmt: skip
    at_3, _ = diagnostics.train_probe(probe, params, ds, 3, seed=3, log=lambda s: None)
    for f in (path / "6").rglob("*"):  # damage every data file of the newest checkpoint
        if f.is_file() and f.stat().st_size > 64 and "meta" not in f.parts:
            f.write_bytes(b"\0" * f.stat().st_size)
    loaded = diagnostics.load_params(probe, str(path), params)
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
        trained, _ = diagnostics.train_probe(
            probe, params, ds, 300, seed=0, chunk_steps=300, log=lambda s: None
        )
        out = diagnostics.make_eval_fn(probe)(trained, test)
        assert out["ce"].shape == (30, T)
        accs[kind] = out["correct"][:, -1].mean()
    assert accs["lstm"] >= 0.75, accs  # chance is 1/3
    assert accs["mlp"] < 0.6, accs


def test_bad_kind_and_missing_preco():
    with pytest.raises(ValueError, match="unknown probe"):
        diagnostics.make_probe("gru", CFG)
    with pytest.raises(ValueError, match="needs a PreCo"):
        diagnostics.make_probe("diagnostic", CFG)
