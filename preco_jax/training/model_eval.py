"""Held-out evaluation of a PreCo model: NLL per horizon against two baselines, and a figure.

Notation as in ``overshoot.py``: the horizon-k prediction from start s scores x_{s+k} given
x_{0:s} and u_{0:s+k-1}; every number is in nats per sensor dimension, averaged over all
pairs (s, s+k) inside the episodes, k = 1..K. Baselines, fitted on the training split:

  marginal     x_{t,d} ~ N(m_d, v_d), the per-dimension training mean and variance;
  persistence  x_{s+k,d} ~ N(x_{s,d}, r_{k,d}^2), r_{k,d}^2 = mean (x_{s+k,d} - x_{s,d})^2.

Both baseline stddevs are floored like the model's (``min_stddev`` times the training
std of the dimension), so a constant sensor gives the same finite score to everyone.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from preco_jax import data as data_lib
from preco_jax import io
from preco_jax.model import mdn
from preco_jax.model.overshoot import finalize, make_overshoot
from preco_jax.model.preco import Params, PreCo, compute_normalizer

_LOG_2PI = np.log(2 * np.pi)


def make_evaluator(
    preco: PreCo, batch_size: int, horizon: int | None = None
) -> Callable[[Params, data_lib.Dataset], dict[str, np.ndarray]]:
    """``evaluate(params, ds) -> {loss, nll_per_horizon [K], nll_prior}`` over all of ``ds``.

    Episodes go through one jitted function in chunks of ``batch_size`` (the last chunk
    padded and masked), so any dataset size compiles once.
    """
    overshoot = make_overshoot(preco, horizon)

    @jax.jit
    def chunk_sums(params, xs, us, w):
        terms = jax.vmap(overshoot.sequence_nll, in_axes=(None, 0, 0))(params, xs, us)
        valid = terms.valid & (w[:, None, None] > 0)
        return {
            "nll_sum": jnp.where(valid, terms.nll, 0.0).sum((0, 1)),
            "count": valid.sum((0, 1)).astype(jnp.float32),
            "prior_sum": jnp.sum(w * terms.prior_nll),
            "prior_count": jnp.sum(w),
        }

    def evaluate(params: Params, ds: data_lib.Dataset) -> dict[str, np.ndarray]:
        total = sum_over_chunks(chunk_sums, params, ds, batch_size)
        return {k: np.asarray(v) for k, v in finalize(total).items()}

    return evaluate


def sum_over_chunks(chunk_sums, params: Params, ds: data_lib.Dataset, batch_size: int) -> dict:
    """``chunk_sums(params, xs [B,T,D], us [B,T,A], w [B]) -> {name: sums}`` added up over
    every episode of ``ds`` in float64, ``batch_size`` at a time; the last chunk is padded
    with copies of weight 0, so any dataset size compiles one program."""
    n = ds.num_episodes
    total = None
    for start in range(0, n, batch_size):
        idx = np.arange(start, start + batch_size)
        w = (idx < n).astype(np.float32)
        idx = np.minimum(idx, n - 1)
        sums = chunk_sums(params, ds.observations[idx], ds.actions[idx], w)
        sums = {k: np.asarray(v, np.float64) for k, v in sums.items()}
        total = sums if total is None else {k: total[k] + sums[k] for k in total}
    return total


def cached_evaluator(preco: PreCo, batch_size: int, horizon: int | None = None):
    """``make_evaluator(preco, ...)``, built (and compiled) once per model object."""
    return _cached_evaluator(preco, batch_size, horizon or preco.config.num_overshoot_steps)


@functools.lru_cache(maxsize=8)
def _cached_evaluator(preco: PreCo, batch_size: int, horizon: int):
    return make_evaluator(preco, batch_size, horizon)


class Baselines(NamedTuple):
    marginal_mean: np.ndarray  # [D]
    marginal_std: np.ndarray  # [D]
    persistence_std: np.ndarray  # [K, D]


def fit_baselines(train_ds: data_lib.Dataset, horizon: int, min_stddev: float) -> Baselines:
    """Fits both baselines on ``train_ds`` for horizons 1..``horizon``."""
    obs = np.asarray(train_ds.observations, np.float64)
    nz = compute_normalizer(train_ds.observations, train_ds.actions)
    floor = min_stddev * nz["obs_std"].astype(np.float64)
    flat = obs.reshape(-1, obs.shape[-1])
    persistence = []
    for k in range(1, horizon + 1):
        if k < obs.shape[1]:
            r = np.sqrt(np.mean((obs[:, k:] - obs[:, :-k]) ** 2, axis=(0, 1)))
        else:
            r = flat.std(0)  # no pair this far apart in training; fall back to the marginal
        persistence.append(np.maximum(r, floor))
    return Baselines(flat.mean(0), np.maximum(flat.std(0), floor), np.stack(persistence))


def _gauss_nll(x, m, s):
    return 0.5 * ((x - m) / s) ** 2 + np.log(s) + 0.5 * _LOG_2PI


def baseline_nll(b: Baselines, ds: data_lib.Dataset) -> dict[str, np.ndarray]:
    """NLL per horizon ``[K]`` of both baselines on the pairs (s, s+k) of ``ds``."""
    obs = np.asarray(ds.observations, np.float64)
    t = obs.shape[1]
    out = {"marginal": [], "persistence": []}
    for k in range(1, b.persistence_std.shape[0] + 1):
        if k >= t:
            out["marginal"].append(np.nan)
            out["persistence"].append(np.nan)
            continue
        target, prev = obs[:, k:], obs[:, :-k]
        out["marginal"].append(_gauss_nll(target, b.marginal_mean, b.marginal_std).mean())
        out["persistence"].append(_gauss_nll(target, prev, b.persistence_std[k - 1]).mean())
    return {k: np.asarray(v) for k, v in out.items()}


def sensor_group(name: str) -> str:
    """The kind of a sensor from its name: ``jointpos_index_ABD`` -> ``jointpos``."""
    return name.split("_", 1)[0]


@functools.lru_cache(maxsize=8)
def _one_step_sums(preco: PreCo):
    """Jitted ``(params, xs [B,T,D], us [B,T,A], w [B]) -> [D]``: the weighted sum over
    episodes of each sensor's filtered one-step NLL summed over t = 1..T-1."""

    def chunk_sums(params, xs, us, w):
        def episode(x, u):
            _, h_p = preco.filter(params, x, u)
            lp = jax.vmap(preco.log_prob, in_axes=(None, 0, 0))(params, h_p[1:], x[1:])
            return -lp.sum(0)  # [D]

        return jnp.einsum("b,bd->d", w, jax.vmap(episode)(xs, us))

    return jax.jit(chunk_sums)


def one_step_by_group(
    preco: PreCo, params: Params, b: Baselines, ds: data_lib.Dataset, batch_size: int = 64
) -> dict[str, dict[str, float]]:
    """Filtered one-step NLL per sensor kind, PreCo against persistence (horizon 1).

    PreCo scores x_t with ``Dec(h_predicted[t])`` (seen x_{0:t-1}, u_{0:t-1}), persistence
    with N(x_{t-1}, r_1^2), over t = 1..T-1 of every episode. The mean over dimensions can
    hide a group the model loses on (joint angles, where persistence is a tight Gaussian),
    hence the split.

    Returns:
      ``{group: {"dims", "model", "persistence", "dims_model_better"}}``, NLLs in nats per
      dimension, plus ``"all"``.
    """
    chunk_sums = _one_step_sums(preco)
    n, t = ds.num_episodes, ds.observations.shape[1]
    total = np.zeros(ds.observations.shape[-1])
    for start in range(0, n, batch_size):  # last chunk padded and masked: one compile
        idx = np.arange(start, start + batch_size)
        w = (idx < n).astype(np.float32)
        idx = np.minimum(idx, n - 1)
        sums = chunk_sums(params, ds.observations[idx], ds.actions[idx], w)
        total += np.asarray(sums, np.float64)
    model = total / (n * (t - 1))
    obs = np.asarray(ds.observations, np.float64)
    pers = _gauss_nll(obs[:, 1:], obs[:, :-1], b.persistence_std[0]).mean((0, 1))
    groups = [sensor_group(s) for s in ds.sensor_names]
    out = {}
    for g in [*dict.fromkeys(groups), "all"]:
        sel = np.asarray([g in ("all", gi) for gi in groups])
        out[g] = {
            "dims": int(sel.sum()),
            "model": float(model[sel].mean()),
            "persistence": float(pers[sel].mean()),
            "dims_model_better": int((model[sel] < pers[sel]).sum()),
        }
    return out


# One sensor of each kind for the figure, where the sensor names say the kind (MPL hand).
FIGURE_GROUPS = ("jointpos_", "touch_", "actuatorfrc_", "accel_")


def figure_dims(z: np.ndarray, sensor_names: tuple[str, ...], num_dims: int) -> list[int]:
    """Dims to plot: in each ``FIGURE_GROUPS`` prefix group present, the sensor that varies
    most in ``z [T, D]`` (standardised; x_0, often a reset transient, left out); then the most
    varying others up to ``num_dims``."""
    spread = z[1:].std(0) if z.shape[0] > 2 else z.std(0)
    picked = []
    for prefix in FIGURE_GROUPS:
        group = [i for i, n in enumerate(sensor_names) if n.startswith(prefix)]
        if group and len(picked) < num_dims:
            picked.append(max(group, key=lambda i: spread[i]))
    rest = [int(i) for i in np.argsort(-spread, kind="stable") if i not in picked]
    return picked + rest[: max(0, num_dims - len(picked))]


@functools.lru_cache(maxsize=8)
def _bands(preco: PreCo):
    """Jitted ``(params, xs_obs, us_obs, us_plan) -> {q05, q50, q95, mean}`` of
    ``predictive_bands``, compiled once per model object."""

    def bands(params, xs_obs, us_obs, us_plan):
        h_c, h_p = preco.filter(params, xs_obs, us_obs)
        hs = jnp.concatenate([h_p, preco.rollout(params, h_c[-1], us_plan)])
        mix = jax.vmap(preco.decode, in_axes=(None, 0))(params, hs)
        out = {f"q{int(q * 100):02d}": mdn.quantile(*mix, q) for q in (0.05, 0.5, 0.95)}
        return {**out, "mean": mdn.mean(*mix)}

    return jax.jit(bands)


def predictive_bands(
    preco: PreCo, params: Params, xs: np.ndarray, us: np.ndarray, start: int, length: int
) -> dict[str, np.ndarray]:
    """Filtered one-step predictions for x_0..x_start, then an open-loop rollout of ``length``.

    Returns ``t [start+1+length]`` and ``q05, q50, q95, mean [start+1+length, D]``.
    """
    out = _bands(preco)(params, xs[: start + 1], us[: start + 1], us[start : start + length])
    return {"t": np.arange(start + 1 + length), **{k: np.asarray(v) for k, v in out.items()}}


def report(
    preco: PreCo,
    params: Params,
    train_ds: data_lib.Dataset,
    test_ds: data_lib.Dataset,
    out_dir: str,
    horizon: int | None = None,
    episode: int = 0,
    num_dims: int = 4,
    batch_size: int | None = None,
    dims: list[str] | None = None,
    rollout_length: int | None = None,
) -> dict[str, Any]:
    """Writes ``eval.json`` and ``eval.png`` to ``out_dir``; returns the numbers.

    ``eval.json`` also holds ``one_step_by_group`` (see that function). NLLs that are not
    finite (a horizon no test pair reaches) are ``null`` there and ``None`` in the result.

    The figure filters test episode ``episode`` up to t = T/3, then rolls out open-loop for
    ``rollout_length`` steps (default ``horizon``), for the sensors named in ``dims``
    (default: ``figure_dims``).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    config = preco.config
    horizon = horizon or config.num_overshoot_steps
    batch_size = batch_size or config.eval_batch_size
    model = cached_evaluator(preco, batch_size, horizon)(params, test_ds)
    fitted = fit_baselines(train_ds, horizon, config.min_stddev)
    base = baseline_nll(fitted, test_ds)
    by_group = one_step_by_group(preco, params, fitted, test_ds, batch_size)

    xs, us = test_ds.observations[episode], test_ds.actions[episode]
    t = xs.shape[0]
    length = min(rollout_length or horizon, t - 2)
    start = max(0, min(t // 3, t - 1 - length))
    bands = predictive_bands(preco, params, xs, us, start, length)
    scale = np.asarray(params["normalizer"]["obs_std"])
    if dims is None:
        dims = figure_dims(xs[: start + 1 + length] / scale, test_ds.sensor_names, num_dims)
    else:
        unknown = [n for n in dims if n not in test_ds.sensor_names]
        if unknown:
            raise ValueError(f"report: no sensor named {', '.join(unknown)}")
        dims = [test_ds.sensor_names.index(n) for n in dims]

    fig, axes = plt.subplots(len(dims) + 1, 1, figsize=(8, 2.2 * (len(dims) + 1)))
    tt = bands["t"]
    for ax, dim in zip(axes[:-1], dims, strict=False):
        ax.fill_between(tt, bands["q05"][:, dim], bands["q95"][:, dim], alpha=0.3, label="5-95%")
        ax.plot(tt, bands["mean"][:, dim], label="predicted mean")
        ax.plot(tt, xs[: len(tt), dim], "k.", ms=3, label="actual")
        ax.axvline(start, color="gray", ls="--", lw=1)
        # y range from t >= 1: a reset transient at x_0 would flatten everything else.
        shown = np.concatenate([xs[1 : len(tt), dim], bands["q05"][1:, dim], bands["q95"][1:, dim]])
        lo, hi = float(shown.min()), float(shown.max())
        pad = 0.08 * (hi - lo) if hi > lo else 1.0
        ax.set_ylim(lo - pad, hi + pad)
        ax.set_ylabel(test_ds.sensor_names[dim], fontsize=8)
    axes[0].set_title(f"test episode {episode}: filtered to t={start}, then open-loop rollout")
    axes[0].legend(fontsize=7, loc="upper left")
    ks = np.arange(1, horizon + 1)
    ax = axes[-1]
    ax.plot(ks, model["nll_per_horizon"], "o-", label="PreCo")
    ax.plot(ks, base["persistence"], "s--", label="persistence")
    ax.plot(ks, base["marginal"], "^--", label="marginal Gaussian")
    ax.set_xlabel("horizon k (steps after the last observation)")
    ax.set_ylabel("test NLL (nats/dim)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    os.makedirs(out_dir, exist_ok=True)
    fig.savefig(os.path.join(out_dir, "eval.png"), dpi=100)
    plt.close(fig)

    result = {
        "horizon": list(range(1, horizon + 1)),
        "model_nll_per_horizon": model["nll_per_horizon"],
        "model_nll_prior": model["nll_prior"],
        "model_loss": model["loss"],
        "marginal_nll_per_horizon": base["marginal"],
        "persistence_nll_per_horizon": base["persistence"],
        "one_step_by_group": by_group,
        "figure": {
            "episode": episode,
            "rollout_start": start,
            "rollout_length": length,
            "dims": [int(d) for d in dims],
            "sensor_names": [test_ds.sensor_names[d] for d in dims],
        },
        "num_test_episodes": test_ds.num_episodes,
        "units": "nats per sensor dimension",
    }
    result = io.to_jsonable(result)  # NaN (a horizon without pairs) -> None
    io.write_json(os.path.join(out_dir, "eval.json"), result)
    return result
