"""Per-timestep evaluation of probes on held-out episodes, the Fig. 4 headline verdict and
the Fig. 4 style figures.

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
open; ``window_summary``), and ``headline_verdict`` says in words whether a run's steps of
a window support the paper's claim. Every figure is written as PNG together with a JSON of all plotted numbers.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Mapping, Sequence

import numpy as np

from preco_jax.collection.policies import PHASES
from preco_jax.diagnostics.windows import WINDOWS, window_masks
from preco_jax.io import write_json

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
) -> dict:
    """All plotted numbers, as a JSON-ready dict.

    Args:
      results: ``results[kind]`` holds ``[N, T]`` arrays ``ce, correct, size_se, yaw_se`` of
        probe ``kind`` on the test episodes.
      shape_class: ``[N]`` class index of each episode's target, into ``class_names``.
      phase: ``[N, T]`` phase index (into ``PHASES``) of each episode and step.
    Returns:
      ``num_episodes``; ``class_names``; ``chance`` (``chance_levels``); ``phase`` (modal phase
      name per t) and ``markers``; ``models[kind]``: ``ce``, ``size_se``, ``yaw_se`` medians
      and ``accuracy`` means per t with 95% bands, ``by_shape[name]`` (keyed by shape name);
      ``prob_better[baseline]``: P(baseline better) per t with band; ``windows[w]``
      (``window_summary`` of the release and rest windows) and ``open_exact`` (the rest
      window's, as before the windows); ``cdf[str(t)][kind]`` at the marked timesteps.
    """
    cls, ph = np.asarray(shape_class), np.asarray(phase)
    if cls.ndim != 1 or ph.ndim != 2 or cls.shape[0] != ph.shape[0] or cls.shape[0] == 0:
        raise ValueError(f"summarize: shape_class {cls.shape} and phase {ph.shape} must be [N], "
                         "[N, T] with N > 0")  # fmt: skip
    bad = (cls < 0) | (cls >= len(class_names))
    if bad.any():
        raise ValueError(f"summarize: shape_class values {sorted(set(cls[bad].tolist()))} outside "
                         f"0..{len(class_names) - 1} ({', '.join(class_names)})")  # fmt: skip
    for kind, r in results.items():
        for key in ("ce", "correct", "size_se", "yaw_se"):
            if np.shape(r[key]) != ph.shape:
                raise ValueError(f"summarize: {kind} {key} is {np.shape(r[key])}, phase {ph.shape}")
    modal = modal_phase(ph)
    markers = phase_markers(modal)
    out = {
        "num_episodes": int(cls.shape[0]),
        "class_names": list(class_names),
        "chance": chance_levels(len(class_names)),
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
    out["windows"] = windows_summary(results, ph, num_boot, seed)
    out["open_exact"] = out["windows"]["rest"]  # the headline's key before the windows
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
                    "p": float(p[0]), "lo": float(lo[0]), "hi": float(hi[0]),
                    "tie": float(np.mean(b == d)),
                }  # fmt: skip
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
) -> dict[str, dict]:
    """``{window: window_summary}`` for every window of ``windows.window_masks(phase)``."""
    return {w: window_summary(results, m, num_boot, seed) for w, m in window_masks(phase).items()}


# The verdict compares the diagnostic with these; the LSTM is the upper bound, reported only.
VERDICT_BASELINES = ("mlp", "randlstm")
VERDICT_WORDS = {
    "supports": "supports the paper's claim",
    "contradicts": "contradicts the paper's claim",
    "inconclusive": "is inconclusive about the paper's claim",
}
_CHANCE_TOL = 1e-6  # float32 CE of an exactly uniform output rounds to ln C within this


def _ci(v: Mapping, key: str, what: str) -> tuple[float, float, float]:
    vals = tuple(v.get(q) for q in (key, "lo", "hi"))
    if any(x is None or not math.isfinite(x) for x in vals):
        raise ValueError(f"headline_verdict: {what} is not finite ({vals}); evaluate again")
    return vals


def _fmt_ci(c: tuple[float, float, float]) -> str:
    return f"{c[0]:.3f} [{c[1]:.3f}, {c[2]:.3f}]"


# How the verdict names each window's steps: (plural noun, "in the steps where ...").
_WINDOW_WORDS = {
    "rest": ("open-hand steps", "the hand is open again after a grasp"),
    "release": ("release steps", "the hand is opening after a grasp (fingers still moving)"),
}


def headline_verdict(open_exact: Mapping, num_classes: int = 3, window: str = "rest") -> dict:
    """Whether a run's steps of one window support the paper's Fig. 4 claim, in words.

    The claim: once the hand is open again after a grasp (no touch), the diagnostic reading
    the frozen PreCo states still knows the shape, where the memoryless MLP (lower bound)
    and the RandLSTM cannot; the end-to-end LSTM is the upper bound. Per baseline in
    ``VERDICT_BASELINES`` the comparison is ``diagnostic_better`` when the diagnostic's 95%
    CI of the median episode CE lies entirely below the baseline's and the band of
    P(baseline better) entirely below 1/2, ``baseline_better`` for the mirror image, else
    ``unclear``. The diagnostic is at chance when its CI reaches ``ln C``.

    Args:
      open_exact: ``window_summary``'s dict of that window (``summary["windows"][window]``;
        ``summary["open_exact"]`` for the rest window).
      num_classes: C, the number of balanced shape classes.
      window: ``rest`` (the claim's own window) or ``release``, where the joint positions
        still carry some of the shape for a memoryless reader; names the steps in the text.
    Returns:
      ``chance`` (ln C, nats); ``code``: ``supports`` (diagnostic better than both and below
      chance), ``contradicts`` (a baseline better than the diagnostic), ``inconclusive``
      or ``no_open_steps``; ``diagnostic_at_chance``; ``comparisons[kind]`` (``lstm`` too
      when present); ``criterion``: what result would support the paper; ``sentence``:
      whether this run does, with its numbers.
    """
    if window not in _WINDOW_WORDS:
        raise ValueError(f"headline_verdict: window {window!r} is not one of {WINDOWS}")
    steps_noun, where = _WINDOW_WORDS[window]
    chance = chance_levels(num_classes)["ce"]
    c_txt = f"ln {num_classes} = {chance:.3f} nats"
    criterion = (
        f"Chance is {c_txt} (a uniform guess over {num_classes} balanced shapes). The paper's "
        f"claim is supported when, in the steps where {where}, "
        "the diagnostic's median cross-entropy is below chance and below both the MLP's "
        "(memoryless lower bound) and the RandLSTM's, with 95% CIs that do not overlap and "
        f"the 95% band of {P_BETTER} below 0.5; the end-to-end LSTM is the upper bound and may be lower still."
    )
    out = {"chance": chance, "criterion": criterion, "comparisons": {}, "window": window}
    n_ep = int(open_exact.get("num_episodes", 0))
    med = open_exact.get("median_ce", {})
    if n_ep == 0 or not med:
        return {**out, "code": "no_open_steps", "diagnostic_at_chance": None,
                "sentence": f"No test episode has {steps_noun} after a grasp, so this run "
                            "cannot test the claim there."}  # fmt: skip
    missing = [k for k in ("diagnostic", *VERDICT_BASELINES) if k not in med]
    if missing:
        raise ValueError(f"headline_verdict: no open-phase CE for {', '.join(missing)}")
    pbs = open_exact.get("prob_better", {})
    d = _ci(med["diagnostic"], "median", "diagnostic median CE")
    at_chance = d[2] >= chance - _CHANCE_TOL
    parts = []
    for k in (*VERDICT_BASELINES, "lstm"):
        if k not in med:
            continue
        b = _ci(med[k], "median", f"{k} median CE")
        p = _ci(pbs[k], "p", f"{P_BETTER} of {k}") if k in pbs else None
        if d[2] < b[1] and (p is None or p[2] < 0.5):
            out["comparisons"][k] = "diagnostic_better"
        elif b[2] < d[1] and (p is None or p[1] > 0.5):
            out["comparisons"][k] = "baseline_better"
        else:
            out["comparisons"][k] = "unclear"
        role = " (upper bound)" if k == "lstm" else ""
        parts.append(f"{SHORT_NAMES.get(k, k)}{role} {_fmt_ci(b)}"
                     + (f", {P_BETTER} {_fmt_ci(p)}" if p is not None else ""))  # fmt: skip
    comp = [out["comparisons"][k] for k in VERDICT_BASELINES]
    if any(c == "baseline_better" for c in comp):
        code = "contradicts"
    elif all(c == "diagnostic_better" for c in comp) and not at_chance:
        code = "supports"
    else:
        code = "inconclusive"

    def names(kinds):
        return " and the ".join(SHORT_NAMES[k] for k in kinds)

    if code == "supports":
        why = f"the diagnostic is below chance and clearly below the {names(VERDICT_BASELINES)}"
    elif code == "contradicts":
        better = [k for k in VERDICT_BASELINES if out["comparisons"][k] == "baseline_better"]
        verb = "reads" if len(better) == 1 else "read"
        why = f"the {names(better)}, without the PreCo states, {verb} the shape better"
    else:
        unclear = [k for k in VERDICT_BASELINES if out["comparisons"][k] != "diagnostic_better"]
        why = (f"the diagnostic is not clearly below the {names(unclear)} (the CIs overlap or "
               f"the band of {P_BETTER} reaches 0.5)" if unclear else
               f"the diagnostic is below the {names(VERDICT_BASELINES)} but not below chance")  # fmt: skip
    if at_chance:
        why += (f"; the diagnostic is at chance (its CI reaches {c_txt}): it carries no shape "
                "information in these steps")  # fmt: skip
    lead = "This run" if window == "rest" else f"In the {window} window, this run"
    sentence = (
        f"{lead} {VERDICT_WORDS[code]}: {why}. "
        f"Median over {n_ep} test episodes ({open_exact.get('num_steps', 0)} {steps_noun}) "
        f"of each episode's mean CE, nats [95% CI]: diagnostic {_fmt_ci(d)}; "
        + "; ".join(parts)
        + "."
    )
    return {**out, "code": code, "diagnostic_at_chance": bool(at_chance), "sentence": sentence}


def _chance_of(summary: dict) -> tuple[int, dict[str, float]]:
    c = len(summary.get("class_names", SHAPE_NAMES))
    return c, chance_levels(c)


def _mark(ax, markers):
    for t in markers["open"]:
        ax.axvline(t, color="k", lw=0.8, ls="-")
    for t in markers["closed"]:
        ax.axvline(t, color="k", lw=0.8, ls="--")


def _legend(ax, markers, **kw):
    """The axis' own entries plus one for each kind of phase marker it shows."""
    from matplotlib.lines import Line2D

    h, lab = ax.get_legend_handles_labels()
    for key, ls, text in (("open", "-", "hand fully open"), ("closed", "--", "hand fully closed")):
        if markers.get(key):
            h.append(Line2D([], [], color="k", lw=0.8, ls=ls))
            lab.append(text)
    ax.legend(h, lab, fontsize=8, **kw)


def plot_fig4(summary: dict, path: str, title: str = "") -> None:
    """Fig. 4: median CE with CI (top), CDFs at marked timesteps (middle), P(baseline
    better) (bottom), each with chance and the phase markers; ``title`` (e.g. "passive,
    size small, seed 0") heads the figure. Writes ``path`` (PNG) and ``path`` with
    ``.json`` of the numbers."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    models, markers = summary["models"], summary["markers"]
    num_classes, chance = _chance_of(summary)
    cdf_t = sorted(summary["cdf"], key=int)
    fig = plt.figure(figsize=(10, 10))
    gs = fig.add_gridspec(3, max(1, len(cdf_t)), height_ratios=(1.3, 0.8, 1))
    ax = fig.add_subplot(gs[0, :])
    for k, m in models.items():
        med = np.asarray(m["ce"]["median"], float)
        t = np.arange(med.size)
        ax.plot(t, med, color=COLORS.get(k), label=LABELS.get(k, k))
        ax.fill_between(t, np.asarray(m["ce"]["lo"], float), np.asarray(m["ce"]["hi"], float),
                        color=COLORS.get(k), alpha=0.25, lw=0)  # fmt: skip
    ax.axhline(chance["ce"], color="gray", lw=1.2, ls=":",
               label=f"chance (ln {num_classes} = {chance['ce']:.3f})")  # fmt: skip
    _mark(ax, markers)
    ax.set_ylim(bottom=0)
    ax.set_ylabel("shape CE (nats), median over episodes")
    ax.set_xlabel("timestep")
    _legend(ax, markers, ncol=4, loc="lower center", bbox_to_anchor=(0.5, 1.0), frameon=False)
    for i, ts in enumerate(cdf_t):
        a = fig.add_subplot(gs[1, i])
        for k, c in summary["cdf"][ts].items():
            a.step(np.asarray(c["x"], float), np.asarray(c["F"], float), where="post",
                   color=COLORS.get(k))  # fmt: skip
        a.axvline(chance["ce"], color="gray", lw=1.2, ls=":")
        phase = summary["phase"][int(ts)]
        a.set_title(f"t={ts} ({phase})", fontsize=9)
        a.set_xscale("symlog", linthresh=1e-2)
        a.set_xlabel("CE (nats)", fontsize=8)
        a.tick_params(labelsize=7)
        if i == 0:
            a.set_ylabel("CDF over episodes")
    ax3 = fig.add_subplot(gs[2, :])
    for k, p in summary.get("prob_better", {}).items():
        pv = np.asarray(p["p"], float)
        t = np.arange(pv.size)
        ax3.plot(t, pv, color=COLORS.get(k), label=LABELS.get(k, k))
        ax3.fill_between(t, np.asarray(p["lo"], float), np.asarray(p["hi"], float),
                         color=COLORS.get(k), alpha=0.25, lw=0)  # fmt: skip
    ax3.axhline(0.5, color="gray", lw=1.2, ls=":", label="0.5: no difference")
    _mark(ax3, markers)
    ax3.set_ylim(0, 1)
    ax3.set_ylabel(P_BETTER)
    ax3.set_xlabel("timestep")
    ax3.set_title("fraction of episodes where the baseline's CE is lower than the diagnostic's "
                  "(ties count ½)", fontsize=9)  # fmt: skip
    _legend(ax3, markers, ncol=6, loc="upper center", bbox_to_anchor=(0.5, -0.2), frameon=False)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    keys = ("phase", "markers", "cdf", "prob_better", "num_episodes", "class_names")
    write_json(
        os.path.splitext(path)[0] + ".json",
        {**{k: summary[k] for k in keys if k in summary}, "title": title, "chance": chance,
         "prob_better_definition": P_BETTER_DEFINITION,
         "ce": {k: m["ce"] for k, m in models.items()}},
    )  # fmt: skip


def plot_accuracy(summary: dict, path: str, title: str = "") -> None:
    """Accuracy per timestep (all episodes, then split by shape) with chance ``1 / C``,
    median size and yaw errors; ``title`` heads the figure. Writes ``path`` (PNG) and its
    ``.json``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    models, markers = summary["models"], summary["markers"]
    num_classes, chance = _chance_of(summary)
    present = {s for m in models.values() for s in m["by_shape"]}
    shapes = [s for s in summary.get("class_names", SHAPE_NAMES) if s in present]
    shapes += sorted(present - set(shapes))
    n = 3 + len(shapes)
    fig, axes = plt.subplots(n, 1, figsize=(10, 2.2 * n + 0.6), sharex=True)
    for k, m in models.items():
        a = np.asarray(m["accuracy"]["mean"], float)
        t = np.arange(a.size)
        axes[0].plot(t, a, color=COLORS.get(k), label=LABELS.get(k, k))
        axes[0].fill_between(t, np.asarray(m["accuracy"]["lo"], float),
                             np.asarray(m["accuracy"]["hi"], float), color=COLORS.get(k), alpha=0.2, lw=0)  # fmt: skip
        axes[1].plot(t, np.asarray(m["size_se"]["median"], float), color=COLORS.get(k))
        axes[2].plot(t, np.asarray(m["yaw_se"]["median"], float), color=COLORS.get(k))
        for i, s in enumerate(shapes):
            if s in m["by_shape"]:
                axes[3 + i].plot(
                    t, np.asarray(m["by_shape"][s]["accuracy"], float), color=COLORS.get(k)
                )
    for i, a in enumerate([axes[0], *axes[3:]]):
        a.axhline(chance["accuracy"], color="gray", lw=1.2, ls=":",
                  label=f"chance (1/{num_classes})" if i == 0 else None)  # fmt: skip
        a.set_ylim(-0.02, 1.02)
    axes[0].set_ylabel("accuracy")
    axes[1].set_ylabel("size SE\n(median, std units)")
    axes[2].set_ylabel("yaw SE (median)")
    for i, s in enumerate(shapes):
        n_s = max(m["by_shape"].get(s, {}).get("num_episodes", 0) for m in models.values())
        axes[3 + i].set_ylabel(f"accuracy\n{s} (n={n_s})")
    for a in axes:
        _mark(a, markers)
    _legend(axes[0], markers, ncol=4, loc="lower center", bbox_to_anchor=(0.5, 1.0), frameon=False)
    axes[-1].set_xlabel("timestep")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    write_json(
        os.path.splitext(path)[0] + ".json",
        {"phase": summary["phase"], "markers": markers, "title": title, "chance": chance,
         "class_names": shapes,
         "models": {k: {q: m[q] for q in ("accuracy", "size_se", "yaw_se", "by_shape")}
                    for k, m in models.items()}},
    )  # fmt: skip
