"""Calibration of open-loop predictions at horizons 1..H: NLL, interval coverage and PIT.

Notation as in ``overshoot.py``: from the filtered state ``h^c_s`` (seen x_{0:s},
u_{0:s-1}) the predictor runs open-loop on the recorded actions u_{s:s+k-1}, and
``Dec(h_{s,k})`` is a mixture per sensor d for x_{s+k,d}, k = 1..H, with CDF

    F_{s,k,d}(x) = sum_i alpha_i Phi((x - mu_i) / sigma_i),
    PIT_{s,k,d}  = F_{s,k,d}(x_{s+k,d}),
    I_c          = [F^{-1}((1 - c) / 2), F^{-1}((1 + c) / 2)]   (central interval of mass c).

A calibrated model has PIT ~ Uniform(0, 1) and P(x_{s+k,d} in I_c) = c at every k. The
quantiles F^{-1} come from bisection on F (``mdn.quantile``), and the coverage at the
headline ``LEVELS`` (50, 90, 95%) is counted from those intervals. F is continuous and
increasing, so x in I_c iff |PIT - 1/2| <= c/2: the reliability curve (nominal c against
observed coverage) at c = j / (B/2), j = 1..B/2-1, is read from the PIT histogram of
B = ``PIT_BINS`` bins; a test checks it against the interval counts.

Starts: H is clipped to T - 1; s = 0, stride, 2 stride, ... with s + H <= T - 1, the same
for every k, so the curves over k compare predictions from the same states. Every number
is a mean over test episodes x starts x the dimensions of a sensor group (``sensor_group``
of the names; ``"all"`` for every dimension). Baselines (``model_eval``: persistence and
the marginal Gaussian, fitted on the training split) are scored on the same pairs.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Callable
from statistics import NormalDist
from typing import Any, NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np

from preco_jax import data as data_lib
from preco_jax import io
from preco_jax.model import mdn
from preco_jax.model.preco import Params, PreCo
from preco_jax.training import calibration_plots as plots
from preco_jax.training import model_eval

LEVELS = (0.5, 0.9, 0.95)
PIT_BINS = 40  # reliability grid c = 0.05, 0.10, ..., 0.95
GOAL_LEVEL, GOAL_RANGE = 0.9, (0.85, 0.95)
TABLE_HORIZONS = (1, 10, 30, 100)
# 40 halvings shrink the bracket [min(mu - 12 sigma), max(mu + 12 sigma)] by 2^-40 ~ 1e-12:
# under a millionth of the narrowest stddev for any bracket under 1e6 of them wide.
NUM_BISECTIONS = 40


def central_intervals(
    mixture: mdn.Mixture, levels: tuple[float, ...] = LEVELS, num_iters: int = NUM_BISECTIONS
) -> tuple[jax.Array, jax.Array]:
    """Central intervals of mass c of each 1-D mixture.

    Args:
      mixture: ``logits, means, stddevs: [..., K]``.
      levels: L masses c in (0, 1).
    Returns:
      ``(lo, hi)``, each ``[L, ...]``: ``F(lo) = (1 - c) / 2``, ``F(hi) = (1 + c) / 2``.
    """
    chex.assert_equal_shape(list(mixture))
    c = jnp.asarray(levels, mixture.means.dtype)
    qs = jnp.concatenate([(1 - c) / 2, (1 + c) / 2])
    bounds = jax.vmap(lambda q: mdn.quantile(*mixture, q, num_iters))(qs)
    return bounds[: len(levels)], bounds[len(levels) :]


def starts_and_horizon(t: int, horizon: int, stride: int) -> tuple[np.ndarray, int]:
    """Start times and the horizon clipped to an episode of ``t`` steps (module docstring)."""
    h = min(horizon, t - 1)
    return np.arange(0, t - h, stride), h


class Calibration(NamedTuple):
    """Functions of one model, horizon and start stride; see ``make_calibration``."""

    predictions: Callable[..., tuple[mdn.Mixture, jax.Array, jax.Array]]
    episode_sums: Callable[..., dict[str, jax.Array]]
    evaluate: Callable[[Params, data_lib.Dataset], dict[str, np.ndarray]]
    bands: Callable[..., dict[str, jax.Array]]
    horizon: int
    stride: int


def make_calibration(
    preco: PreCo, horizon: int = 100, stride: int = 10, batch_size: int | None = None
) -> Calibration:
    """The calibration statistics of ``preco``'s open-loop rollouts up to ``horizon`` steps.

    ``predictions(params, xs [T,D], us [T,A]) -> (mixture [S,H,D,K], targets [S,H,D],
    log_prob [S,H,D])`` for the starts of ``starts_and_horizon``; ``episode_sums`` their
    sums over starts; ``evaluate(params, ds)`` those sums over every episode of ``ds``
    (float64 numpy); ``bands(params, xs, us, start, qs [Q])`` one rollout's quantiles.
    """
    if horizon < 1 or stride < 1:
        raise ValueError(f"calibration: horizon and stride must be >= 1, got {horizon}, {stride}")
    config = preco.config
    d, a = config.observation_size, config.action_size
    batch_size = batch_size or config.eval_batch_size
    decode = jax.vmap(preco.decode, in_axes=(None, 0))
    log_prob = jax.vmap(preco.log_prob, in_axes=(None, 0, 0))

    def _rollouts(params, h_c, us, starts, h):
        idx = starts[:, None] + np.arange(h)[None, :]  # [S, H]: index of u_{s+k-1}
        hs = jax.vmap(preco.rollout, in_axes=(None, 0, 0))(params, h_c[starts], us[idx])
        return hs, idx

    def predictions(params: Params, xs: jax.Array, us: jax.Array):
        """Every start's H predictions of one episode; ``xs [T, D]``, ``us [T, A]`` raw."""
        chex.assert_shape(xs, (None, d))
        chex.assert_shape(us, (xs.shape[0], a))
        starts, h = starts_and_horizon(xs.shape[0], horizon, stride)
        h_c, _ = preco.filter(params, xs, us)
        hs, idx = _rollouts(params, h_c, us, starts, h)  # hs [S, H, state]
        flat = hs.reshape(-1, hs.shape[-1])
        targets = xs[idx + 1]  # [S, H, D]
        mix = decode(params, flat)
        lp = log_prob(params, flat, targets.reshape(-1, d))
        shape = (len(starts), h)
        mix = mdn.Mixture(*(v.reshape(shape + v.shape[1:]) for v in mix))
        return mix, targets, lp.reshape(shape + (d,))

    def episode_sums(params: Params, xs: jax.Array, us: jax.Array) -> dict[str, jax.Array]:
        """Sums over the starts of one episode.

        Returns ``nll [H, D]``, ``inside [L, H, D]`` (truth in the central interval of each
        of ``LEVELS``), ``pit_hist [H, D, PIT_BINS]`` (counts), ``count []`` (starts).
        """
        mix, x, lp = predictions(params, xs, us)
        s, h = x.shape[:2]
        lo, hi = central_intervals(mix)  # [L, S, H, D]
        pit = mdn.cdf(*mix, x)
        bins = jnp.clip(jnp.floor(pit * PIT_BINS), 0, PIT_BINS - 1).astype(jnp.int32)
        k_idx = jnp.broadcast_to(jnp.arange(h)[None, :, None], bins.shape)
        d_idx = jnp.broadcast_to(jnp.arange(d)[None, None, :], bins.shape)
        hist = jnp.zeros((h, d, PIT_BINS), jnp.float32).at[k_idx, d_idx, bins].add(1.0)
        return {
            "nll": -lp.sum(0),
            "inside": ((lo <= x) & (x <= hi)).sum(1).astype(jnp.float32),
            "pit_hist": hist,
            "count": jnp.asarray(s, jnp.float32),
        }

    @jax.jit
    def chunk_sums(params, xs, us, w):
        """Sums over a chunk ``xs [B,T,D]``, ``us [B,T,A]`` with weights ``w [B]`` (0 = padding),
        one episode at a time (a ``lax.scan``), so memory stays one episode's."""

        def body(total, inputs):
            x, u, wi = inputs
            sums = episode_sums(params, x, u)
            return jax.tree.map(lambda t, v: t + wi * v, total, sums), None

        zeros = jax.eval_shape(episode_sums, params, xs[0], us[0])
        zeros = jax.tree.map(lambda v: jnp.zeros(v.shape, v.dtype), zeros)
        total, _ = jax.lax.scan(body, zeros, (xs, us, w))
        return total

    def evaluate(params: Params, ds: data_lib.Dataset) -> dict[str, np.ndarray]:
        """``episode_sums`` over every episode of ``ds``, float64; chunks of ``batch_size``
        (the last one padded and masked), so any dataset size compiles once."""
        _check_dataset(ds, d, a)
        total = model_eval.sum_over_chunks(chunk_sums, params, ds, batch_size)
        if not np.all(np.isfinite(total["nll"])):
            raise FloatingPointError(
                f"calibration: non-finite NLL on {ds.num_episodes} test episodes"
            )
        return total

    @functools.partial(jax.jit, static_argnames="length")
    def _bands(params, xs, us, start, qs, length):
        h_c, _ = preco.filter(params, xs, us)
        u = jax.lax.dynamic_slice_in_dim(us, start, length)
        mix = decode(params, preco.rollout(params, h_c[start], u))  # [length, D, K]
        quant = jax.vmap(lambda q: mdn.quantile(*mix, q, NUM_BISECTIONS))(qs)
        return {"quantiles": quant, "mean": mdn.mean(*mix)}

    def bands(params: Params, xs, us, start: int, qs) -> dict[str, jax.Array]:
        """Quantiles ``[Q, H', D]`` and means ``[H', D]`` of x_{start+1..start+H'} from
        ``h_corrected[start]`` of one episode, H' = min(H, T - 1 - start)."""
        length = min(horizon, xs.shape[0] - 1 - start)
        if length < 1:
            raise ValueError(
                f"calibration: start {start} leaves no step of a {xs.shape[0]}-step episode"
            )
        return _bands(params, xs, us, start, jnp.asarray(qs, jnp.float32), length)

    return Calibration(predictions, episode_sums, evaluate, bands, horizon, stride)


@functools.lru_cache(maxsize=8)
def cached_calibration(preco: PreCo, horizon: int, stride: int, batch_size: int) -> Calibration:
    """``make_calibration``, built (and compiled) once per model object and arguments."""
    return make_calibration(preco, horizon, stride, batch_size)


def _check_dataset(ds: data_lib.Dataset, d: int, a: int) -> None:
    obs, act = ds.observations, ds.actions
    if obs.ndim != 3 or obs.shape[-1] != d or act.shape[:2] != obs.shape[:2] or act.shape[-1] != a:
        raise ValueError(
            f"calibration: episodes must be [N, T, {d}] and [N, T, {a}], got "
            f"{obs.shape} and {act.shape}"
        )
    if obs.shape[0] < 1 or obs.shape[1] < 2:
        raise ValueError(f"calibration: needs an episode of >= 2 steps, got {obs.shape[:2]}")
    if not (np.all(np.isfinite(obs)) and np.all(np.isfinite(act))):
        raise ValueError("calibration: non-finite observations or actions")


def _gauss_nll(x, m, s):
    return 0.5 * ((x - m) / s) ** 2 + np.log(s) + 0.5 * np.log(2 * np.pi)


def baseline_sums(b: model_eval.Baselines, ds: data_lib.Dataset, starts: np.ndarray, h: int):
    """Persistence and marginal Gaussian on the pairs (s, s+k) of ``starts``, k = 1..h.

    Returns ``{name: {"nll": [H, D], "inside": [L, H, D]}}`` sums over episodes and starts.
    """
    obs = np.asarray(ds.observations, np.float64)
    prev = obs[:, starts]  # [N, S, D]
    z = np.asarray([NormalDist().inv_cdf((1 + c) / 2) for c in LEVELS])[:, None, None, None]
    out = {"persistence": {"nll": [], "inside": []}, "marginal": {"nll": [], "inside": []}}
    for k in range(1, h + 1):  # numpy on the host: one [N, S, D] slice per horizon
        target = obs[:, starts + k]
        for name, m, s in (
            ("persistence", prev, b.persistence_std[k - 1]),
            ("marginal", b.marginal_mean, b.marginal_std),
        ):
            out[name]["nll"].append(_gauss_nll(target, m, s).sum((0, 1)))
            out[name]["inside"].append((np.abs(target - m) <= z * s).sum((1, 2)))
    return {n: {k: np.stack(v, axis=-2) for k, v in o.items()} for n, o in out.items()}


def reliability_levels() -> np.ndarray:
    """Nominal masses c = j / (B/2), j = 1..B/2-1, of the reliability curve: ``[R]``."""
    half = PIT_BINS // 2
    return np.arange(1, half) / half


def tables(sums: dict, base: dict, sensor_names: tuple[str, ...]) -> dict[str, dict]:
    """Per sensor group (``model_eval.sensor_group``, then ``"all"``), means over the
    group's dimensions of the ``evaluate`` sums and the ``baseline_sums``.

    Returns ``{group: {"dims", "nll": {"model", "persistence", "marginal"} [H],
    "coverage": {method: [L, H]}, "reliability": [H, R], "pit_hist": [H, B] (counts)}}``.
    """
    groups = [model_eval.sensor_group(n) for n in sensor_names]
    half = PIT_BINS // 2
    out = {}
    for g in [*dict.fromkeys(groups), "all"]:
        sel = np.asarray([g in ("all", gi) for gi in groups])
        n = sums["count"] * sel.sum()  # predictions per horizon
        pit = sums["pit_hist"][:, sel].sum(1)  # [H, B]
        cum = np.cumsum(pit, axis=-1)
        inner = np.stack([cum[:, half + j - 1] - cum[:, half - j - 1] for j in range(1, half)], -1)
        out[g] = {
            "dims": int(sel.sum()),
            "nll": {
                "model": sums["nll"][:, sel].sum(-1) / n,
                **{k: v["nll"][:, sel].sum(-1) / n for k, v in base.items()},
            },
            "coverage": {
                "model": sums["inside"][..., sel].sum(-1) / n,
                **{k: v["inside"][..., sel].sum(-1) / n for k, v in base.items()},
            },
            "reliability": inner / n,
            "pit_hist": pit,
        }
    return out


def summary(tab: dict[str, dict], horizon: int) -> dict[str, Any]:
    """The stage record: per group, 90% coverage and NLLs at ``TABLE_HORIZONS`` (those <=
    ``horizon``, and ``horizon``), the coverage range over all horizons and whether the goal
    (``GOAL_RANGE`` at every horizon) is met."""
    ks = sorted({k for k in TABLE_HORIZONS if k <= horizon} | {horizon})
    li = LEVELS.index(GOAL_LEVEL)
    out = {
        "horizon": horizon,
        "table_horizons": ks,
        "goal_level": GOAL_LEVEL,
        "goal_range": list(GOAL_RANGE),
        "groups": {},
    }
    for g, t in tab.items():
        cov = t["coverage"]["model"][li]
        worst = int(np.argmax(np.abs(cov - GOAL_LEVEL)))
        out["groups"][g] = {
            "dims": t["dims"],
            "coverage90": [float(cov[k - 1]) for k in ks],
            "persistence_coverage90": [float(t["coverage"]["persistence"][li][k - 1]) for k in ks],
            "coverage90_min": float(cov.min()),
            "coverage90_max": float(cov.max()),
            "worst_horizon": worst + 1,
            "goal_met": bool(np.all((cov >= GOAL_RANGE[0]) & (cov <= GOAL_RANGE[1]))),
            "nll": {m: [float(v[k - 1]) for k in ks] for m, v in t["nll"].items()},
        }
    return out


def band_cases(ds: data_lib.Dataset, h: int, num: int = 3) -> list[tuple[int, int, bool]]:
    """Up to ``num`` ``(episode, start, in_contact)`` for the bands figure, all starts
    leaving ``h`` steps: the first start without contact and the first in contact (in the
    first episode that has both, else the first that has either), then the latest start."""
    t = ds.episode_length
    last = t - 1 - h
    if last < 0:
        return []
    lo = min(1, last)  # x_0 can be a reset transient
    contact = np.asarray(ds.contact).reshape(ds.num_episodes, t).astype(bool)[:, lo : last + 1]
    both = np.flatnonzero(contact.any(1) & ~contact.all(1))
    e = int(both[0]) if both.size else 0
    cases = []
    for want in (False, True):
        hit = np.flatnonzero(contact[e] == want)
        if hit.size:
            cases.append((e, lo + int(hit[0]), want))
    if (e, last, bool(contact[e, -1])) not in cases:
        cases.append((e, last, bool(contact[e, -1])))
    return cases[:num]


def report(
    preco: PreCo,
    params: Params,
    train_ds: data_lib.Dataset,
    test_ds: data_lib.Dataset,
    out_dir: str,
    horizon: int = 100,
    stride: int = 10,
    batch_size: int | None = None,
    sensors_per_group: int = 2,
) -> dict[str, Any]:
    """Writes ``calibration.json`` (the per-horizon, per-group tables), ``calibration.npz``
    (the per-dimension sums), ``reliability.png``, ``pit.png``, ``coverage.png`` and
    ``bands.png`` to ``out_dir``; returns ``summary``."""
    config = preco.config
    cal = cached_calibration(preco, horizon, stride, batch_size or config.eval_batch_size)
    sums = cal.evaluate(params, test_ds)
    starts, h = starts_and_horizon(test_ds.episode_length, horizon, stride)
    fitted = model_eval.fit_baselines(train_ds, h, config.min_stddev)
    base = baseline_sums(fitted, test_ds, starts, h)
    tab = tables(sums, base, test_ds.sensor_names)
    record = {
        **summary(tab, h),
        "stride": stride,
        "num_starts": len(starts),
        "num_test_episodes": test_ds.num_episodes,
    }
    os.makedirs(out_dir, exist_ok=True)
    np.savez(
        os.path.join(out_dir, "calibration.npz"),
        **sums,
        **{f"{k}_{n}": v for k, o in base.items() for n, v in o.items()},
    )
    io.write_json(
        os.path.join(out_dir, "calibration.json"),
        indent=None,
        obj={
            "summary": record,
            "horizons": list(range(1, h + 1)),
            "starts": starts,
            "num_test_episodes": test_ds.num_episodes,
            "levels": list(LEVELS),
            "reliability_levels": reliability_levels(),
            "pit_bins": PIT_BINS,
            "units": "NLL in nats per sensor dimension; coverage as fractions",
            "groups": tab,
        },
    )
    goal = (LEVELS.index(GOAL_LEVEL), GOAL_LEVEL, GOAL_RANGE)
    plots.plot_reliability(
        tab,
        record["table_horizons"],
        reliability_levels(),
        goal,
        os.path.join(out_dir, "reliability.png"),
    )
    plots.plot_pit(tab, h, os.path.join(out_dir, "pit.png"))
    plots.plot_coverage(tab, h, goal, os.path.join(out_dir, "coverage.png"))
    qs = (0.05, 0.25, 0.5, 0.75, 0.95)
    cases = []
    for e, s, touching in band_cases(test_ds, h):
        xs, us = test_ds.observations[e], test_ds.actions[e]
        b = cal.bands(params, xs, us, s, qs)
        cases.append(
            {
                "episode": e,
                "start": s,
                "contact": touching,
                "truth": xs[s + 1 : s + 1 + h],
                **{k: np.asarray(v) for k, v in b.items()},
            }
        )
    scale = np.asarray(params["normalizer"]["obs_std"])
    plots.plot_bands(
        cases,
        qs,
        test_ds.sensor_names,
        scale,
        sensors_per_group,
        os.path.join(out_dir, "bands.png"),
    )
    return record
