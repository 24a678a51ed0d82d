"""Orientation awareness (paper Section 7.3, Fig. 10): where does the turntable point?

Notation: an episode is ``xs [T, D]``, ``us [T, A]``; its hidden angle ``theta`` (radians,
fixed per episode) is regressed as ``y = (sin theta, cos theta)``, continuous across the
0 / 2 pi wrap. Each probe maps features ``f_t`` through a per-timestep MLP head to
``yhat_t [2]``, trained on ``|yhat_t - y|^2 / 2`` summed over time (probe_training.py's Adam
machinery, ``train_probe``); the predicted angle is ``atan2(yhat_sin, yhat_cos)``:

    diagnostic  f_t = stop_gradient(h^c_t)   frozen PreCo corrector states
    mlp         f_t = x_t                     the raw sensors, no memory (lower bound)
    lstm        f_t = LSTM(x_{0:t})           trained end to end (upper bound)

The angular error of a prediction is ``|wrap(thetahat - theta)|`` in [0, pi], wrap onto
(-pi, pi]. Per timestep: the median error over test episodes with a 95% bootstrap band,
and the bootstrap probability that the model features fail to improve on the sensors,
``P*(median_t err_diagnostic >= median_t err_mlp)`` over paired resamples of the episodes.
"""

from __future__ import annotations

import functools
from typing import Any

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from preco_jax import data as data_lib
from preco_jax.diagnostics.evaluation import bootstrap_ci
from preco_jax.diagnostics.probes import Lstm, Probe, ProbeConfig, probe_features
from preco_jax.model.preco import PreCo

KINDS = ("diagnostic", "mlp", "lstm")


def wrap(a):
    """Angles onto (-pi, pi] (numpy or jax arrays)."""
    return -(((-a) + np.pi) % (2 * np.pi) - np.pi)


def angular_error(pred, theta):
    """|wrap(pred - theta)| in [0, pi], elementwise (radians)."""
    d = np.asarray(pred, np.float64) - np.asarray(theta, np.float64)
    return np.abs(np.arctan2(np.sin(d), np.cos(d)))


def predicted_angle(y):
    """``y [..., 2]`` = (sin, cos) -> angle in (-pi, pi]."""
    y = np.asarray(y, np.float64)
    return np.arctan2(y[..., 0], y[..., 1])


def angle_targets(ds: data_lib.Dataset) -> dict[str, np.ndarray]:
    """``{"sc": [N, 2]}``: (sin, cos) of each episode's ``angle`` label."""
    a = np.asarray(ds.labels["angle"], np.float64)
    return {"sc": np.stack([np.sin(a), np.cos(a)], -1).astype(np.float32)}


class _Head(nn.Module):
    hidden_size: int
    depth: int

    @nn.compact
    def __call__(self, f):
        for _ in range(self.depth):
            f = nn.relu(nn.Dense(self.hidden_size)(f))
        return nn.Dense(2)(f)


@functools.cache
def make_orientation_probe(kind: str, config: ProbeConfig, preco: PreCo | None = None) -> Probe:
    """Probe ``kind`` (one of ``KINDS``) of the angle; ``diagnostic`` needs ``preco``.

    Its params are ``{"trainable", "frozen"}`` as in ``probes.make_probe``; ``loss(params,
    xs, us, y)`` with ``y = {"sc": [2]}`` returns ``(se [T], {"se": [T]})``."""
    if kind not in KINDS:
        raise ValueError(f"unknown orientation probe {kind!r}; expected one of {', '.join(KINDS)}")
    if kind == "diagnostic" and preco is None:
        raise ValueError("the diagnostic probe needs a PreCo model")
    head = _Head(config.hidden_size, config.head_depth)
    lstm = Lstm(config.hidden_size, config.scan_unroll)

    features = probe_features(kind, preco, lstm)

    def init(rng, obs_mean=None, obs_std=None, preco_params=None, feat_mean=None, feat_std=None):
        """Params for sensor statistics ``[D]`` (mlp, lstm) or ``preco_params`` and the
        PreCo state statistics ``[S]`` (diagnostic)."""
        k_lstm, k_head = jax.random.split(rng)
        frozen: dict[str, Any] = {}
        trainable: dict[str, Any] = {}
        if kind == "diagnostic":
            feat = preco.config.state_size
            frozen["preco"] = preco_params
            frozen["feat_mean"] = jnp.zeros(feat) if feat_mean is None else jnp.asarray(feat_mean)
            frozen["feat_std"] = jnp.ones(feat) if feat_std is None else jnp.asarray(feat_std)
        else:
            frozen["obs_mean"] = jnp.asarray(obs_mean, jnp.float32)
            frozen["obs_std"] = jnp.asarray(obs_std, jnp.float32)
            feat = int(frozen["obs_mean"].shape[0])
            if kind == "lstm":
                trainable["lstm"] = lstm.init(k_lstm, jnp.zeros((2, feat)))["params"]
                feat = config.hidden_size
        trainable["head"] = head.init(k_head, jnp.zeros(feat))["params"]
        return {"trainable": trainable, "frozen": frozen}

    def apply(params, xs, us):
        """``xs [T, D]``, ``us [T, A]`` -> ``{"sc": [T, 2]}`` (sin, cos) predictions."""
        chex.assert_rank([xs, us], 2)
        f = features(params["frozen"], params["trainable"], xs, us)
        return {
            "sc": jax.vmap(lambda ft: head.apply({"params": params["trainable"]["head"]}, ft))(f)
        }

    def loss(params, xs, us, y):
        se = 0.5 * jnp.sum((apply(params, xs, us)["sc"] - y["sc"]) ** 2, -1)
        return se, {"se": se}

    return Probe(init, apply, loss, kind, config)


@functools.lru_cache(maxsize=16)
def _predict_fn(probe: Probe):
    return jax.jit(jax.vmap(lambda p, x, u: probe.apply(p, x, u)["sc"], in_axes=(None, 0, 0)))


def predict(probe: Probe, params, ds: data_lib.Dataset, batch_size: int = 64) -> np.ndarray:
    """(sin, cos) predictions ``[N, T, 2]`` of one seed's ``params`` on ``ds``."""
    fn = _predict_fn(probe)
    out = [
        np.asarray(
            fn(
                params,
                jnp.asarray(ds.observations[s : s + batch_size]),
                jnp.asarray(ds.actions[s : s + batch_size]),
            )
        )
        for s in range(0, ds.num_episodes, batch_size)
    ]
    return np.concatenate(out)


def summarize(
    errors: dict[str, np.ndarray],
    num_boot: int,
    seed: int = 0,
    baseline: str = "mlp",
    model: str = "diagnostic",
) -> dict:
    """Per-timestep statistics of angular errors ``errors[kind] [N, T]`` (radians).

    Returns (JSON-ready): per kind the median error in degrees with its 95% bootstrap band
    (``median``, ``lo``, ``hi``, each ``[T]``); ``p_fail [T]``: the fraction of paired
    bootstrap resamples of the episodes in which the model's median error is not below the
    baseline's, with ``p_fail_lo``, ``p_fail_hi`` its 95% band over 20 batches of resamples.
    """
    shapes = {k: np.shape(v) for k, v in errors.items()}
    if len(set(shapes.values())) != 1:
        raise ValueError(f"summarize: error arrays differ in shape: {shapes}")
    out: dict[str, Any] = {"num_episodes": int(next(iter(shapes.values()))[0]), "kinds": {}}
    for k, e in errors.items():
        med, lo, hi = bootstrap_ci(np.rad2deg(e), np.median, num_boot, 0.95, seed)
        out["kinds"][k] = {"median": med.tolist(), "lo": lo.tolist(), "hi": hi.tolist()}
    m, b = np.asarray(errors[model], np.float64), np.asarray(errors[baseline], np.float64)
    idx = np.random.default_rng(seed + 1).integers(0, m.shape[0], (num_boot, m.shape[0]))
    fail = np.median(m[idx], axis=1) >= np.median(b[idx], axis=1)  # [num_boot, T]
    batches = fail[: (num_boot // 20) * 20].reshape(20, -1, fail.shape[-1]).mean(1)
    out["p_fail"] = fail.mean(0).tolist()
    out["p_fail_lo"] = np.quantile(batches, 0.025, axis=0).tolist()
    out["p_fail_hi"] = np.quantile(batches, 0.975, axis=0).tolist()
    return out


def polar_cones(pred: np.ndarray, theta: np.ndarray, step: int) -> dict:
    """At ``step``: each test episode's predicted angle rotated so that its truth is 0
    (``wrap(thetahat - theta)``, radians), and the 50th and 75th percentile error cones."""
    rel = wrap(predicted_angle(pred[:, step]) - np.asarray(theta, np.float64))
    err = np.abs(rel)
    return {
        "relative": rel.tolist(),
        "cone50": float(np.percentile(err, 50)),
        "cone75": float(np.percentile(err, 75)),
    }
