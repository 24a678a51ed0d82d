"""Per-timestep evaluation of probes on held-out episodes: the Fig. 4 statistics (the
verdict in words is ``verdict.py``, the figures ``fig4.py``).

Notation: ``losses [N, T]`` holds one probe's loss for each of N test episodes at each of
T timesteps; C is the number of (balanced) shape classes, so a probe that outputs the
uniform distribution has cross-entropy ``ln C`` (chance: 1.099 nats for C = 3) and
accuracy ``1 / C``. Statistics (paper Fig. 4):

  median_ci      per t, the median over episodes with a percentile-bootstrap band
                 (episodes resampled with replacement, ``num_boot`` times).
  prob_better    per t, P(baseline better) = (1/N) sum_n (1[b_nt < d_nt] + 1/2 1[b_nt = d_nt]):
                 the chance that the baseline's loss on an episode is lower than the
                 diagnostic's, comparing the two probes episode by episode (both see the same
                 episodes), ties (e.g. both at uniform, CE = ln C exactly) counting one half,
                 so two identical probes score exactly 1/2. Bands: bootstrap over episodes.
  ecdf           the empirical CDF of losses at chosen timesteps.

"P(baseline better)" carries this one definition everywhere: the ``prob_better`` keys of
``summarize``, ``open_phase_summary`` (``mean_prob_better``) and ``open_episode_summary``,
the verdict and the figures' axis.

Phases index ``preco_jax.collection.policies.PHASES``; ``phase_markers`` gives the centres of the
runs of the modal phase that are fully ``open`` (solid lines) and fully ``closed`` (dashed).
The headline is computed per window after the first grasp (``diagnostics.windows``:
``release``, the hand opening with the fingers still moving, and ``rest``, the hand settled
open; ``window_summary``), and ``verdict.headline_verdict`` says in words whether a run's
steps of a window support the paper's claim.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence

import numpy as np

from preco_jax.collection.policies import PHASES
from preco_jax.diagnostics.sensitivity import chance_ce
from preco_jax.diagnostics.windows import WINDOWS, before_grasp_mask, window_masks

COLORS = {"mlp": "#6ccc80", "randlstm": "#e9c040", "lstm": "#d02e33", "diagnostic": "#2115a0"}
LABELS = {
    "mlp": "MLP (sensors)",
    "randlstm": "RandLSTM (sensors)",
    "lstm": "LSTM (sensors)",
    "diagnostic": "Diagnostic (PreCo states)",
}
BASELINES = ("mlp", "lstm", "randlstm")
SHORT_NAMES = {"mlp": "MLP", "randlstm": "RandLSTM", "lstm": "LSTM", "diagnostic": "diagnostic"}
SHAPE_NAMES = ("box", "cylinder", "ellipsoid")  # envs.mpl_hand_model.SHAPE_NAMES, by class index
P_BETTER = "P(baseline better)"
P_BETTER_DEFINITION = (
    "P(baseline better): fraction of test episodes where the baseline's loss is lower than "
    "the diagnostic's, ties (equal losses) counting one half; 0.5 = no difference"
)


def bootstrap_ci(
    samples: np.ndarray,
    stat: Callable[..., np.ndarray] = np.median,
    num_boot: int = 1000,
    level: float = 0.95,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Percentile bootstrap of ``stat`` over axis 0.

    Args:
      samples: ``[N, ...]`` (e.g. ``[N, T]`` losses); ``stat(x, axis=0)`` reduces axis 0.
    Returns:
      ``(estimate, lo, hi)``, each ``samples.shape[1:]``.
    """
    x = np.asarray(samples, np.float64)
    if x.shape[0] < 1:
        raise ValueError("bootstrap_ci: no samples")
    idx = np.random.default_rng(seed).integers(0, x.shape[0], (num_boot, x.shape[0]))
    boots = np.stack([stat(x[i], axis=0) for i in idx])
    a = (1.0 - level) / 2
    return stat(x, axis=0), np.quantile(boots, a, axis=0), np.quantile(boots, 1 - a, axis=0)


def median_ci(losses: np.ndarray, num_boot: int = 1000, seed: int = 0):
    """Median over episodes per timestep with a 95% bootstrap band: ``[N, T]`` -> 3 x ``[T]``."""
    return bootstrap_ci(losses, np.median, num_boot, 0.95, seed)


def _better_score(baseline, diagnostic, name: str) -> np.ndarray:
    """Per episode and step: 1 where the baseline's loss is lower, 1/2 on a tie, else 0."""
    b, d = np.asarray(baseline, np.float64), np.asarray(diagnostic, np.float64)
    if b.shape != d.shape:
        raise ValueError(f"{name}: shapes differ, {b.shape} vs {d.shape}")
    return (b < d) + 0.5 * (b == d)


def prob_better(baseline: np.ndarray, diagnostic: np.ndarray) -> np.ndarray:
    """Per timestep, P(baseline better): the fraction of episodes where the baseline's loss is
    lower than the diagnostic's, ties counting one half.

    Args: ``baseline``, ``diagnostic``: ``[N, T]`` on the same episodes. Returns ``[T]``.
    """
    return np.mean(_better_score(baseline, diagnostic, "prob_better"), axis=0)


def prob_better_ci(baseline, diagnostic, num_boot: int = 1000, seed: int = 0):
    """``prob_better`` with a 95% bootstrap band over episodes: 3 x ``[T]``."""
    score = _better_score(baseline, diagnostic, "prob_better_ci")
    return bootstrap_ci(score, np.mean, num_boot, 0.95, seed)


def ecdf(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Empirical CDF of ``values [N]``: sorted values and ``(i + 1) / N``."""
    v = np.sort(np.asarray(values, np.float64))
    return v, np.arange(1, v.size + 1) / v.size


def modal_phase(phase: np.ndarray) -> np.ndarray:
    """The most common phase index over episodes at each timestep: ``[N, T]`` -> ``[T]``."""
    p = np.asarray(phase, np.int64)
    counts = np.stack([(p == k).sum(0) for k in range(len(PHASES))])
    return np.argmax(counts, 0)


def phase_markers(modal: np.ndarray) -> dict[str, list[int]]:
    """Centres of the contiguous runs of modal phase ``open`` and ``closed``."""
    out: dict[str, list[int]] = {"open": [], "closed": []}
    t, n = 0, len(modal)
    while t < n:
        e = t
        while e + 1 < n and modal[e + 1] == modal[t]:
            e += 1
        name = PHASES[int(modal[t])]
        if name in out:
            out[name].append((t + e) // 2)
        t = e + 1
    return out


def _py(x):
    a = np.asarray(x, np.float64)
    return [None if not np.isfinite(v) else float(v) for v in a.ravel()] if a.ndim else float(a)


def chance_levels(num_classes: int) -> dict[str, float]:
    """Chance for ``num_classes`` balanced classes: the uniform guess's CE ``ln C`` (nats) and
    accuracy ``1 / C``."""
    if isinstance(num_classes, bool) or not isinstance(num_classes, (int, np.integer)):
        raise ValueError(f"num_classes must be an integer, got {num_classes!r}")
    if num_classes < 2:
        raise ValueError(f"num_classes must be at least 2, got {num_classes}")
    return {"ce": math.log(num_classes), "accuracy": 1.0 / num_classes}


def summarize(
    results: Mapping[str, Mapping[str, np.ndarray]],
    shape_class: np.ndarray,
    phase: np.ndarray,
    num_boot: int = 1000,
    seed: int = 0,
    class_names: Sequence[str] = SHAPE_NAMES,
    window_results: Mapping[str, Mapping[str, Mapping[str, np.ndarray]]] | None = None,
) -> dict:
    """All plotted numbers, as a JSON-ready dict.

    Args:
      results: ``results[kind]`` holds ``[N, T]`` arrays ``ce, correct, size_se, yaw_se`` of
        probe ``kind`` on the test episodes.
      shape_class: ``[N]`` class index of each episode's target, into ``class_names``.
      phase: ``[N, T]`` phase index (into ``PHASES``) of each episode and step.
      window_results: optional ``{window: results}``: the losses window ``window``'s
        headline is computed from (the probes selected on that window's validation steps,
        ``suite.py``); a window without an entry uses ``results``.
    Returns:
      ``num_episodes``; ``class_names``; ``chance`` (``chance_levels``); ``phase`` (modal phase
      name per t) and ``markers``; ``models[kind]``: ``ce``, ``size_se``, ``yaw_se`` medians
      and ``accuracy`` means per t with 95% bands, ``by_shape[name]`` (keyed by shape name);
      ``prob_better[baseline]``: P(baseline better) per t with band; ``windows[w]``
      (``window_summary`` of the release and rest windows) and ``open_exact`` (the rest
      window's, as before the windows); ``control``: ``window_summary`` of the open steps
      before the first grasp (the verdict's prior check); ``cdf[str(t)][kind]`` at the
      marked timesteps.
    """
    cls, ph = np.asarray(shape_class), np.asarray(phase)
    if cls.ndim != 1 or ph.ndim != 2 or cls.shape[0] != ph.shape[0] or cls.shape[0] == 0:
        raise ValueError(
            f"summarize: shape_class {cls.shape} and phase {ph.shape} must be [N], "
            "[N, T] with N > 0"
        )
    bad = (cls < 0) | (cls >= len(class_names))
    if bad.any():
        raise ValueError(
            f"summarize: shape_class values {sorted(set(cls[bad].tolist()))} outside "
            f"0..{len(class_names) - 1} ({', '.join(class_names)})"
        )
    for kind, r in results.items():
        for key in ("ce", "correct", "size_se", "yaw_se"):
            if np.shape(r[key]) != ph.shape:
                raise ValueError(f"summarize: {kind} {key} is {np.shape(r[key])}, phase {ph.shape}")
    modal = modal_phase(ph)
    markers = phase_markers(modal)
    out = {
        "num_episodes": int(cls.shape[0]),
        "class_names": list(class_names),
        "chance": {
            **chance_levels(len(class_names)),
            "test_split_ce": chance_ce(cls, len(class_names)),
        },
        "phase": [PHASES[int(k)] for k in modal],
        "markers": markers,
        "models": {},
    }
    for kind, r in results.items():
        m = {}
        for key in ("ce", "size_se", "yaw_se"):
            med, lo, hi = median_ci(r[key], num_boot, seed)
            m[key] = {"median": _py(med), "lo": _py(lo), "hi": _py(hi)}
        acc, alo, ahi = bootstrap_ci(r["correct"], np.mean, num_boot, 0.95, seed)
        m["accuracy"] = {"mean": _py(acc), "lo": _py(alo), "hi": _py(ahi)}
        m["by_shape"] = {}
        for c, name in enumerate(class_names):
            sel = cls == c
            if sel.any():
                m["by_shape"][name] = {
                    "num_episodes": int(sel.sum()),
                    "ce_median": _py(np.median(r["ce"][sel], 0)),
                    "accuracy": _py(np.mean(r["correct"][sel], 0)),
                }
        out["models"][kind] = m
    if "diagnostic" in results:
        out["prob_better"] = {}
        for kind in BASELINES:
            if kind in results:
                p, lo, hi = prob_better_ci(
                    results[kind]["ce"], results["diagnostic"]["ce"], num_boot, seed
                )
                out["prob_better"][kind] = {"p": _py(p), "lo": _py(lo), "hi": _py(hi)}
    out["windows"] = windows_summary(results, ph, num_boot, seed, window_results)
    out["open_exact"] = out["windows"]["rest"]  # the headline's key before the windows
    out["control"] = window_summary(results, before_grasp_mask(ph), num_boot, seed)
    cdf_t = sorted(markers["open"][:3] + markers["closed"][:2])
    out["cdf"] = {
        str(t): {
            k: dict(zip(("x", "F"), map(_py, ecdf(r["ce"][:, t])), strict=True))
            for k, r in results.items()
        }
        for t in cdf_t
    }
    return out


def open_phase_summary(summary: dict) -> dict:
    """Headline numbers over the timesteps whose modal phase is ``open`` after the first
    grasp (the open run before any contact carries no shape information for anyone):
    each model's mean of the per-timestep median CE (``mean_median_ce``) and mean accuracy,
    and for each baseline the fraction of those timesteps where the diagnostic's CI lies
    entirely below (``diag_ci_below``) or above (``diag_ci_above``) the baseline's, and the
    mean over them of P(baseline better) (``mean_prob_better``; ties count one half)."""
    phase = np.array(summary["phase"])
    first_grasp = int(np.argmax(phase != "open")) if np.any(phase != "open") else len(phase)
    is_open = (phase == "open") & (np.arange(len(phase)) >= first_grasp)
    models = summary["models"]
    out = {"num_open_timesteps": int(is_open.sum()), "mean_median_ce": {}}
    if not is_open.any():
        return out
    for k, m in models.items():
        out["mean_median_ce"][k] = float(np.mean(np.asarray(m["ce"]["median"], float)[is_open]))
        out.setdefault("mean_accuracy", {})[k] = float(
            np.mean(np.asarray(m["accuracy"]["mean"], float)[is_open])
        )
    if "diagnostic" in models:
        d = models["diagnostic"]["ce"]
        dlo, dhi = (np.asarray(d[k], float)[is_open] for k in ("lo", "hi"))
        for k in BASELINES:
            if k in models:
                b = models[k]["ce"]
                blo, bhi = (np.asarray(b[q], float)[is_open] for q in ("lo", "hi"))
                out.setdefault("diag_ci_below", {})[k] = float(np.mean(dhi < blo))
                out.setdefault("diag_ci_above", {})[k] = float(np.mean(dlo > bhi))
                out.setdefault("mean_prob_better", {})[k] = float(
                    np.mean(np.asarray(summary["prob_better"][k]["p"], float)[is_open])
                )
    return out


def open_after_grasp_mask(phase: np.ndarray) -> np.ndarray:
    """``[N, T]`` bool: the rest window, steps where that episode's own phase is ``open``
    after its first grasp (``windows.window_masks(phase)["rest"]``)."""
    return window_masks(phase)["rest"]


def window_summary(
    results: Mapping[str, Mapping[str, np.ndarray]],
    mask: np.ndarray,
    num_boot: int = 1000,
    seed: int = 0,
) -> dict:
    """Headline statistics over each episode's own steps of one window.

    Per model, each test episode's mean CE over its masked steps; reported as the median
    over episodes with a 95% bootstrap band (``median_ce[kind]``: ``median, lo, hi``), and
    for each baseline P(baseline better) over episodes, comparing episode means episode by
    episode, ties counting one half, with a band (``prob_better[kind]``: ``p, lo, hi``) and
    the fraction of tied episodes (``tie``). Episodes without a masked step are left out;
    ``num_episodes`` counts the ones used, ``num_steps`` their masked steps.

    Args:
      results: ``results[kind]["ce"]``: ``[N, T]`` losses of probe ``kind``.
      mask: ``[N, T]`` bool, the window's steps (``windows.window_masks``).
    """
    mask = np.asarray(mask, bool)
    has = mask.any(1)
    out = {"num_episodes": int(has.sum()), "num_steps": int(mask.sum()), "median_ce": {}}
    if not has.any():
        return out
    m = mask[has].astype(np.float64)
    per_ep = {}
    for k, r in results.items():
        ce = np.asarray(r["ce"], np.float64)
        if ce.shape != mask.shape:
            raise ValueError(f"window_summary: {k} ce is {ce.shape}, mask {mask.shape}")
        per_ep[k] = (ce[has] * m).sum(1) / m.sum(1)
    for k, v in per_ep.items():
        med, lo, hi = bootstrap_ci(v, np.median, num_boot, 0.95, seed)
        out["median_ce"][k] = {"median": float(med), "lo": float(lo), "hi": float(hi)}
    if "diagnostic" in per_ep:
        for k in BASELINES:
            if k in per_ep:
                b, d = per_ep[k][:, None], per_ep["diagnostic"][:, None]
                p, lo, hi = prob_better_ci(b, d, num_boot, seed)
                out.setdefault("prob_better", {})[k] = {
                    "p": float(p[0]),
                    "lo": float(lo[0]),
                    "hi": float(hi[0]),
                    "tie": float(np.mean(b == d)),
                }
    return out


def open_episode_summary(
    results: Mapping[str, Mapping[str, np.ndarray]],
    phase: np.ndarray,
    num_boot: int = 1000,
    seed: int = 0,
    window: str = "rest",
) -> dict:
    """``window_summary`` over window ``window`` (``windows.WINDOWS``; default the rest
    window, each episode's own ``open`` steps after its first grasp) of ``phase [N, T]``."""
    masks = window_masks(phase)
    if window not in masks:
        raise ValueError(f"open_episode_summary: window {window!r} is not one of {WINDOWS}")
    return window_summary(results, masks[window], num_boot, seed)


def windows_summary(
    results: Mapping[str, Mapping[str, np.ndarray]],
    phase: np.ndarray,
    num_boot: int = 1000,
    seed: int = 0,
    window_results: Mapping[str, Mapping[str, Mapping[str, np.ndarray]]] | None = None,
) -> dict[str, dict]:
    """``{window: window_summary}`` for every window of ``windows.window_masks(phase)``, and
    ``all`` (every step); window ``w`` reads ``window_results[w]`` when given, else
    ``results``."""
    chosen = dict(window_results or {})
    masks = {**window_masks(phase), "all": np.ones(np.shape(phase), bool)}
    return {w: window_summary(chosen.get(w, results), m, num_boot, seed) for w, m in masks.items()}


# The verdict compares the diagnostic with these; the LSTM is the upper bound, reported only.
