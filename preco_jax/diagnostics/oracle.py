"""The oracle check: does the training loss ask the PreCo state to remember the shape?

The **oracle** is the same PreCo, trained the same way on the same episodes, but told the
target's shape: a one-hot of ``shape_class`` is appended to every action (``with_label``).
The predictor reads an action at every step, so the oracle never has to carry the shape in
its state. The label is an input, not a target: both models' decoders score the same
sensors, so their NLLs compare pair by pair.

Windows of overshooting pairs. The loss (``model/overshoot.py``) scores x_{s+k} predicted
open-loop from h^c_s, k = 1..K. Contact is per step (``Dataset.contact``); a contact run is
a maximal stretch of contact steps, a gap the no-contact steps between two runs:

  approach  s before the episode's first contact, s+k in the first contact run. Nothing of
            this episode's shape can be remembered yet: the oracle's gain here is what the
            shape is worth to the loss when a grasp begins.
  regrasp   s in a gap that follows a contact run, s+k in the run that ends the gap. A model
            that kept the last grasp's shape in its state could predict these as well as
            the oracle does; one that forgot is left where it was on ``approach``.
  all       every pair the loss scores (its prior term aside).

Reading, with gain = NLL(plain) - NLL(oracle) in nats per sensor. Two separately trained
models differ everywhere by their training noise, so each window's gain is read against
the all-pairs gain: excess = gain(window) - gain(all). A regrasp excess near 0 while the
approach excess is not means the plain model remembers; a regrasp excess near the approach
excess means it forgot; and the regrasp excess times the regrasp share of all pairs
estimates what a perfect memory could lower the training loss by, so a tiny product says
the loss gives the model no reason to remember, whatever its size.
"""

from __future__ import annotations

import dataclasses
import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np

from preco_jax import data as data_lib
from preco_jax.config import PreCoConfig
from preco_jax.model.overshoot import future_windows
from preco_jax.model.preco import Params, PreCo

WINDOWS = ("approach", "regrasp", "all")


def oracle_config(
    config: PreCoConfig, num_classes: int = data_lib.NUM_SHAPE_CLASSES
) -> PreCoConfig:
    """``config`` with room for the label in the actions."""
    return dataclasses.replace(config, action_size=config.action_size + num_classes)


def with_label(
    ds: data_lib.Dataset, num_classes: int = data_lib.NUM_SHAPE_CLASSES
) -> data_lib.Dataset:
    """``ds`` with ``one_hot(shape_class)`` appended to every action: ``[N, T, A + C]``."""
    cls = np.asarray(ds.labels["shape_class"])
    if (
        cls.shape != (ds.num_episodes,)
        or cls.min(initial=0) < 0
        or cls.max(initial=0) >= num_classes
    ):
        raise ValueError(f"with_label: shape_class must be [N] in 0..{num_classes - 1}")
    one_hot = np.eye(num_classes, dtype=ds.actions.dtype)[cls]
    tiled = np.broadcast_to(one_hot[:, None], (*ds.actions.shape[:2], num_classes))
    meta = {**ds.meta, "oracle": "one-hot shape_class appended to the actions"}
    return dataclasses.replace(ds, actions=np.concatenate([ds.actions, tiled], -1), meta=meta)


def _runs(contact: np.ndarray) -> np.ndarray:
    """``[N, T]`` index of the contact run each step is in (-1 off contact), counted from 0
    within each episode."""
    c = np.asarray(contact, bool)
    starts = c & ~np.pad(c, ((0, 0), (1, 0)))[:, :-1]
    return np.where(c, np.cumsum(starts, 1) - 1, -1)


def close_short_gaps(contact: np.ndarray, min_gap: int) -> np.ndarray:
    """``contact [N, T]`` with every gap shorter than ``min_gap`` steps filled: a finger
    losing touch for a step or two is still the same grasp, not a release and regrasp."""
    c = np.array(contact, bool)
    for row in c:
        on = np.flatnonzero(row)
        if on.size > 1:
            for a, b in zip(on[:-1], on[1:], strict=True):
                if 1 < b - a <= min_gap:
                    row[a + 1 : b] = True
    return c


def pair_windows(contact: np.ndarray, num_steps: int, min_gap: int = 5) -> dict[str, np.ndarray]:
    """The pairs (s, s+k) of each window (module docstring).

    Args:
      contact: ``[N, T]`` bool; num_steps: K; min_gap: gaps shorter than this many steps
        count as contact (``close_short_gaps``).
    Returns:
      ``{window: bool [N, T, K]}``; entry ``[n, s, k-1]`` is the pair (s, s+k).
    """
    c = np.asarray(contact, bool)
    if c.ndim != 2:
        raise ValueError(f"pair_windows: contact must be [N, T], got {c.shape}")
    c = close_short_gaps(c, min_gap)
    n, t = c.shape
    run = _runs(c)
    # Runs started up to each step; after a no-contact step the next run has that index.
    started = np.cumsum(c & ~np.pad(c, ((0, 0), (1, 0)))[:, :-1], 1)
    next_run = np.where(c, -1, started)
    target = np.arange(t)[:, None] + np.arange(1, num_steps + 1)[None, :]  # [T, K]: s + k
    valid = target <= t - 1
    target_run = run[:, np.minimum(target, t - 1)]  # [N, T, K]
    lands = valid[None] & (target_run == next_run[:, :, None]) & (next_run[:, :, None] >= 0)
    return {
        "approach": lands & (started == 0)[:, :, None],
        "regrasp": lands & (started > 0)[:, :, None],
        "all": np.broadcast_to(valid[None], (n, t, num_steps)).copy(),
    }


def make_pair_nll(preco: PreCo, num_steps: int):
    """``pair_sums(params, xs [B,T,D], us [B,T,A], masks [B,W,T,K]) -> (sums [B,W,D], counts
    [B,W])``: per episode and window, the summed NLL of each sensor over the window's pairs,
    predicted open-loop from the filtered states as the overshooting loss does."""
    config = preco.config

    def episode(params, xs, us, masks):
        h_c, _ = preco.filter(params, xs, us)
        us_k, xs_k, _ = future_windows(xs, us, num_steps)

        def one_start(h, us_s, xs_s):
            def step(h, inp):
                u, x = inp
                h = preco.predict(params, h, u)
                return h, -preco.log_prob(params, h, x)

            return jax.lax.scan(step, h, (us_s, xs_s), unroll=config.scan_unroll)[1]

        nll = jax.vmap(one_start)(h_c, us_k, xs_k)  # [T, K, D]
        m = masks.astype(nll.dtype)
        return jnp.einsum("wtk,tkd->wd", m, nll), m.sum((1, 2))

    @jax.jit
    def pair_sums(params: Params, xs, us, masks):
        chex.assert_rank([xs, us, masks], [3, 3, 4])
        chex.assert_equal_shape_prefix([xs, us, masks], 1)
        return jax.vmap(episode, in_axes=(None, 0, 0, 0))(params, xs, us, masks)

    return pair_sums


@functools.lru_cache(maxsize=8)
def _cached_pair_nll(preco: PreCo, num_steps: int):
    return make_pair_nll(preco, num_steps)


def episode_window_nll(
    preco: PreCo,
    params: Params,
    ds: data_lib.Dataset,
    masks: dict[str, np.ndarray],
    num_steps: int,
    batch_size: int = 16,
) -> tuple[np.ndarray, np.ndarray]:
    """Per-episode sums of ``make_pair_nll`` over all of ``ds`` in fixed-size chunks (one
    compile): ``(sums [N, W, D], counts [N, W])`` in float64, W = the masks' order."""
    fn = _cached_pair_nll(preco, num_steps)
    stacked = np.stack([masks[w] for w in masks], 1)  # [N, W, T, K]
    n = ds.num_episodes
    sums, counts = [], []
    for start in range(0, n, batch_size):
        idx = np.minimum(np.arange(start, start + batch_size), n - 1)
        s, c = fn(params, ds.observations[idx], ds.actions[idx], stacked[idx])
        keep = min(batch_size, n - start)
        sums.append(np.asarray(s, np.float64)[:keep])
        counts.append(np.asarray(c, np.float64)[:keep])
    return np.concatenate(sums), np.concatenate(counts)


def _ratio_ci(num: np.ndarray, den: np.ndarray, num_boot: int, seed: int, ref=None):
    """sum(num) / sum(den) over episodes with a 95% percentile bootstrap over episodes;
    with ``ref = (num_r, den_r)``, of the difference to that ratio, resampled jointly."""
    idx = np.random.default_rng(seed).integers(0, num.shape[0], (num_boot, num.shape[0]))

    def ratio(n, d, axis=None):
        return n.sum(axis) / np.where(d.sum(axis) > 0, d.sum(axis), np.nan)

    est, boots = ratio(num, den), ratio(num[idx], den[idx], 1)
    if ref is not None:
        est, boots = est - ratio(*ref), boots - ratio(ref[0][idx], ref[1][idx], 1)
    boots = boots[np.isfinite(boots)]
    lo, hi = np.quantile(boots, [0.025, 0.975]) if boots.size else (np.nan, np.nan)
    return float(est), float(lo), float(hi)


def compare(
    plain: tuple[PreCo, Params],
    oracle: tuple[PreCo, Params],
    ds: data_lib.Dataset,
    num_boot: int = 1000,
    seed: int = 0,
    groups: tuple[str, ...] | None = None,
    min_gap: int = 5,
) -> dict:
    """Held-out NLL of the plain and the oracle model on each window, per sensor group.

    Args:
      plain, oracle: ``(model, params)``; the oracle's actions carry the label
        (``with_label(ds)`` is fed to it here, ``ds`` to the plain model).
      ds: held-out episodes with ``contact`` and ``shape_class``.
      groups: a group name per sensor (default ``model_eval.sensor_group`` of the names).
      min_gap: shorter gaps are part of the grasp (``pair_windows``).
    Returns:
      ``{"num_steps": K, "min_gap", "num_episodes", "loss_pairs", "windows": {w: {"pairs",
      "share", "episodes", "groups": {g: {"dims", "plain", "oracle", "gain", "excess", and
      ``_lo``/``_hi`` of both}}}}}``: NLLs in nats per sensor dimension over the window's
      pairs, ``gain = plain - oracle`` with a 95% bootstrap band over episodes, ``excess``
      = the window's gain minus the all-pairs gain (bootstrapped jointly): what the label
      is worth there beyond the two models' overall difference; ``share`` = the window's
      pairs / all pairs.
      A window with no pair has ``pairs = 0`` and no groups.
    """
    from preco_jax.training.model_eval import sensor_group

    k = plain[0].config.num_overshoot_steps
    if oracle[0].config.num_overshoot_steps != k:
        raise ValueError("compare: the plain and oracle models overshoot different K")
    names = groups or tuple(sensor_group(s) for s in ds.sensor_names)
    if len(names) != ds.observations.shape[-1]:
        raise ValueError(
            f"compare: {len(names)} group names for {ds.observations.shape[-1]} sensors"
        )
    masks = pair_windows(ds.contact, k, min_gap)
    p_sums, counts = episode_window_nll(*plain, ds, masks, k)
    o_sums, _ = episode_window_nll(*oracle, with_label(ds), masks, k)
    names_arr = np.asarray(names)
    all_pairs = counts[:, WINDOWS.index("all")].sum()
    out = {
        "num_steps": k,
        "min_gap": min_gap,
        "num_episodes": ds.num_episodes,
        "loss_pairs": int(all_pairs),
        "windows": {},
    }
    # Per group, the all-pairs gain's terms: two separately trained models differ
    # everywhere by their training noise, so a window's gain is read against it (excess).
    wa = WINDOWS.index("all")
    all_gain = {}
    for g in [*dict.fromkeys(names), "all"]:
        sel = names_arr == g if g != "all" else np.ones(len(names), bool)
        all_gain[g] = ((p_sums[:, wa, sel] - o_sums[:, wa, sel]).sum(1), counts[:, wa] * sel.sum())
    for wi, w in enumerate(masks):
        c = counts[:, wi]
        entry = {
            "pairs": int(c.sum()),
            "share": float(c.sum() / max(all_pairs, 1)),
            "episodes": int((c > 0).sum()),
            "groups": {},
        }
        if c.sum() > 0:
            for g in [*dict.fromkeys(names), "all"]:
                sel = names_arr == g if g != "all" else np.ones(len(names), bool)
                dims = int(sel.sum())
                p = p_sums[:, wi, sel].sum(1)
                o = o_sums[:, wi, sel].sum(1)
                gain, lo, hi = _ratio_ci(p - o, c * dims, num_boot, seed)
                ref = all_gain[g]
                ex, ex_lo, ex_hi = _ratio_ci(p - o, c * dims, num_boot, seed, ref)
                entry["groups"][g] = {
                    "dims": dims,
                    "plain": float(p.sum() / (c.sum() * dims)),
                    "oracle": float(o.sum() / (c.sum() * dims)),
                    "gain": gain,
                    "gain_lo": lo,
                    "gain_hi": hi,
                    "excess": ex,
                    "excess_lo": ex_lo,
                    "excess_hi": ex_hi,
                }
        out["windows"][w] = entry
    return out


def memory_bound(result: dict, group: str = "all") -> float | None:
    """What a perfect shape memory could lower the training loss by (nats per sensor over
    all pairs), estimated as the regrasp excess times the regrasp share; None without
    pairs."""
    w = result["windows"]["regrasp"]
    if not w["pairs"]:
        return None
    return w["groups"][group]["excess"] * w["share"]
